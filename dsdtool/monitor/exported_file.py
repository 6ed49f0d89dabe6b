"""An exported file of ``dsdtool export`` as it is read back: its input and output names, the
dsdtool metadata it carries (ONNX ``metadata_props["dsdtool"]`` / TorchScript extra file
``dsdtool.json``) and running it (onnxruntime for ``.onnx``, ``torch.jit`` otherwise).

onnxruntime and onnx are the ``deploy`` extra; a missing one is a ConfigError naming it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dsdtool.core.errors import ConfigError

METADATA_KEY = "dsdtool"           # ONNX metadata_props key
EXTRA_FILE = "dsdtool.json"        # TorchScript _extra_files name
METADATA_FORMAT = 1
INPUT_NAMES, OUTPUT_NAMES = ("image",), ("score", "depth", "map")
DEPLOY_EXTRA = 'pip install "dsdtool[deploy]"'


def _onnxruntime():
    try:
        import onnxruntime
    except ImportError:
        raise ConfigError(f"--model *.onnx: running an exported file needs onnxruntime; {DEPLOY_EXTRA}") from None
    return onnxruntime


def session_of(path: Path, device: str = "cpu"):
    """An onnxruntime InferenceSession of ``path`` on ``device`` (cpu, or cuda where onnxruntime has CUDA)."""
    ort = _onnxruntime()
    providers = ["CPUExecutionProvider"]
    if str(device).startswith("cuda"):
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            raise ConfigError(f"--device {device}: this onnxruntime has no CUDA provider "
                              "(pip install onnxruntime-gpu), or pass --device cpu")
        index = str(device).partition(":")[2] or "0"
        providers = [("CUDAExecutionProvider", {"device_id": int(index)}), "CPUExecutionProvider"]
    opts = ort.SessionOptions()
    opts.log_severity_level = 3  # warnings of constant-folded initialisers are not the user's
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=providers)
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own kinds for a bad file
        raise ConfigError(f"{path}: onnxruntime cannot load it ({type(exc).__name__}: {str(exc)[:160]}); "
                          "export it again with dsdtool export --format onnx") from None


def load_file(path: Path):
    """``run(x) -> (score, depth, map)`` of an exported file, x (1, 3, H, W) float32 in [0, 1]
    (onnxruntime for ``.onnx``, ``torch.jit`` otherwise), loaded once."""
    path = Path(path)
    if path.suffix.lower() == ".onnx":
        sess = session_of(path)
        return lambda x: tuple(sess.run(list(OUTPUT_NAMES), {INPUT_NAMES[0]: np.ascontiguousarray(x, np.float32)}))
    import torch

    mod = torch.jit.load(str(path), map_location="cpu")

    def run(x):
        with torch.no_grad():
            return tuple(t.numpy() for t in mod(torch.from_numpy(np.ascontiguousarray(x, np.float32))))

    return run


def run_file(path: Path, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(score, depth, map) of an exported file for one input ``x`` (:func:`load_file`)."""
    return load_file(path)(x)


def read_metadata(path: Path) -> dict:
    """The dsdtool metadata of an exported file; ConfigError naming the file when it has none."""
    path = Path(path)
    fix = "export it with `dsdtool export ... --format onnx|torchscript` (docs/deployment.md, Export)"
    if path.suffix.lower() == ".onnx":
        try:
            import onnx
        except ImportError:
            raise ConfigError(f"{path}: reading an ONNX file needs the onnx package; {DEPLOY_EXTRA}") from None
        try:
            proto = onnx.load(str(path), load_external_data=False)
        except Exception as exc:  # noqa: BLE001 - a damaged or foreign file raises anything from protobuf
            raise ConfigError(f"{path}: not a readable ONNX file ({type(exc).__name__}); {fix}") from None
        props = {p.key: p.value for p in proto.metadata_props}
        text = props.get(METADATA_KEY)
    else:
        import torch

        files = {EXTRA_FILE: ""}
        try:
            torch.jit.load(str(path), map_location="cpu", _extra_files=files)
        except Exception as exc:  # noqa: BLE001
            raise ConfigError(f"{path}: not a readable TorchScript file ({type(exc).__name__}); {fix}") from None
        text = files[EXTRA_FILE] or None
    if not text:
        raise ConfigError(f"{path}: has no dsdtool metadata (no {METADATA_KEY!r} entry: not written by dsdtool export); {fix}")
    try:
        meta = json.loads(text)
    except ValueError:
        raise ConfigError(f"{path}: its dsdtool metadata is not JSON; {fix}") from None
    missing = [k for k in ("detector", "variant", "threshold", "network") if k not in meta]
    if missing:
        raise ConfigError(f"{path}: its dsdtool metadata lacks {', '.join(missing)}; {fix}")
    return meta
