"""Monodepth2 (ResNet encoder + depth decoder), its released file format and its feature taps.

Parameter for parameter the same as nianticlabs/monodepth2 (``networks/resnet_encoder.py``,
``networks/depth_decoder.py``, ``layers.py``): released ``encoder.pth`` / ``depth.pth``
load into these modules, and files written by :func:`save_monodepth2` load into
Monodepth2's own ``test_simple.py`` / ``evaluate_depth.py``.

Feature taps (names used by the cache and the detectors): ``X0`` the image as fed to the
encoder (RGB in [0, 1] at the model resolution; the (x - 0.45) / 0.225 normalisation is done
inside the encoder, as in Monodepth2), ``stem`` relu(bn1(conv1)) at H/2, ``X1``..``X4`` the
outputs of ResNet layer1..layer4 (64@H/4, 128@H/8, 256@H/16, 512@H/32 for ResNet-18) and
``disp`` the scale-0 sigmoid disparity (B, 1, H, W), X_N.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dsdtool.core.errors import CheckpointError
from dsdtool.core.outputs import atomic_path, atomic_write_text
from dsdtool.models.layers import FEATURE_NAMES
from dsdtool.models.resnet import RESNET_LAYOUTS, ResNet

log = logging.getLogger(__name__)

MD2_MEAN = 0.45  # Monodepth2's input normalisation (not ImageNet's), one scalar for RGB
MD2_STD = 0.225
MIN_DEPTH = 0.1  # disp_to_depth range used for training and evaluation by Monodepth2
MAX_DEPTH = 100.0
NUM_CH_DEC = (16, 32, 64, 128, 256)
ENCODER_EXTRA_KEYS = ("height", "width", "use_stereo")
LAYER_STRIDES = {"X0": 1, "stem": 2, "X1": 4, "X2": 8, "X3": 16, "X4": 32}
ENCODER_FILE, DEPTH_FILE = "encoder.pth", "depth.pth"
CONFIG_FILE = "mde_config.json"  # written by `dsdtool train-mde` next to the two .pth files
IMAGE_RESIZE = "PIL LANCZOS on uint8 RGB (as Monodepth2 test_simple.py / its KITTI loader)"
DISP_RESIZE = "cv2 INTER_LINEAR of the scaled disparity, then depth = 1/disp (as Monodepth2 evaluate_depth.py)"
GT_RESIZE = "cv2 INTER_NEAREST of the depth map (0 stays invalid)"


def disp_to_depth(disp, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH):
    """Sigmoid disparity -> (scaled_disp, depth) as Monodepth2's ``layers.disp_to_depth``.

    scaled = 1/max + (1/min - 1/max) * disp; depth = 1/scaled (metres for metric models).
    Works on tensors and numpy arrays of any shape.
    """
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    scaled = min_disp + (max_disp - min_disp) * disp
    return scaled, 1.0 / scaled


def depth_to_disp(depth, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH):
    """The inverse of :func:`disp_to_depth`: depth in metres -> sigmoid-range disparity."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return (1.0 / depth - min_disp) / (max_disp - min_disp)


# --- networks --------------------------------------------------------------------------


class ResnetEncoder(nn.Module):
    """Monodepth2's encoder: a torchvision-layout ResNet under ``encoder.``, normalising inside."""

    def __init__(self, num_layers: int = 18):
        super().__init__()
        self.encoder = ResNet(num_layers).freeze_classifier()  # the forward reads the stages only
        self.num_layers = num_layers
        self.num_ch_enc = np.array(self.encoder.stage_channels)

    def forward(self, input_image: torch.Tensor) -> list[torch.Tensor]:
        """(B, 3, H, W) RGB in [0, 1] -> [stem, X1, X2, X3, X4]."""
        x = (input_image - MD2_MEAN) / MD2_STD
        return self.encoder.stages(x)


class Conv3x3(nn.Module):
    """Reflection pad 1 + 3x3 conv with bias (Monodepth2 ``layers.Conv3x3``)."""

    def __init__(self, cin: int, cout: int, use_refl: bool = True):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1) if use_refl else nn.ZeroPad2d(1)
        self.conv = nn.Conv2d(int(cin), int(cout), 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """Conv3x3 + ELU (Monodepth2 ``layers.ConvBlock``)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = Conv3x3(cin, cout)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.nonlin(self.conv(x))


def upsample(x: torch.Tensor) -> torch.Tensor:
    """Nearest-neighbour x2 upsampling (Monodepth2 ``layers.upsample``)."""
    return F.interpolate(x, scale_factor=2, mode="nearest")


class DepthDecoder(nn.Module):
    """Monodepth2's depth decoder; keys ``decoder.<i>`` as in the released ``depth.pth``.

    num_output_channels: channels of each ``dispconv`` head (1 for Monodepth2).
    uncertainty: adds one extra head per scale, ``uncertconv`` (module indices after the
    dispconvs, so a released depth.pth still maps onto the disparity part), whose raw output
    is returned as ``("uncert", s)`` (e.g. a log-variance for a teacher-student student).
    Outputs: ``("disp", s)`` = sigmoid(dispconv_s), (B, C, H / 2**s, W / 2**s), s in scales.
    """

    def __init__(self, num_ch_enc, scales=range(4), num_output_channels: int = 1,
                 use_skips: bool = True, uncertainty: bool = False):
        super().__init__()
        self.num_ch_enc = [int(c) for c in num_ch_enc]
        self.num_ch_dec = NUM_CH_DEC
        self.scales = tuple(scales)
        self.num_output_channels = num_output_channels
        self.use_skips = use_skips
        self.uncertainty = uncertainty
        convs: OrderedDict = OrderedDict()
        for i in range(4, -1, -1):
            cin = self.num_ch_enc[-1] if i == 4 else self.num_ch_dec[i + 1]
            convs[("upconv", i, 0)] = ConvBlock(cin, self.num_ch_dec[i])
            cin = self.num_ch_dec[i] + (self.num_ch_enc[i - 1] if use_skips and i > 0 else 0)
            convs[("upconv", i, 1)] = ConvBlock(cin, self.num_ch_dec[i])
        for s in self.scales:
            convs[("dispconv", s)] = Conv3x3(self.num_ch_dec[s], num_output_channels)
        if uncertainty:
            for s in self.scales:
                convs[("uncertconv", s)] = Conv3x3(self.num_ch_dec[s], num_output_channels)
        self._index = {k: i for i, k in enumerate(convs)}
        self.decoder = nn.ModuleList(list(convs.values()))

    def conv(self, *key) -> nn.Module:
        return self.decoder[self._index[key]]

    def forward(self, input_features: list[torch.Tensor]) -> dict:
        outputs = {}
        x = input_features[-1]
        for i in range(4, -1, -1):
            x = self.conv("upconv", i, 0)(x)
            x = [upsample(x)]
            if self.use_skips and i > 0:
                x.append(input_features[i - 1])
            x = self.conv("upconv", i, 1)(torch.cat(x, 1))
            if i in self.scales:
                outputs[("disp", i)] = torch.sigmoid(self.conv("dispconv", i)(x))
                if self.uncertainty:
                    outputs[("uncert", i)] = self.conv("uncertconv", i)(x)
        return outputs


class Monodepth2(nn.Module):
    """Encoder + decoder. ``forward(x)`` -> decoder outputs; ``features(x)`` -> named taps."""

    def __init__(self, num_layers: int = 18, scales=range(4), num_output_channels: int = 1,
                 uncertainty: bool = False):
        super().__init__()
        self.encoder = ResnetEncoder(num_layers)
        self.depth = DepthDecoder(self.encoder.num_ch_enc, scales, num_output_channels,
                                  uncertainty=uncertainty)

    @staticmethod
    def _check_input(x: torch.Tensor) -> None:
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"expected (B, 3, H, W) RGB, got shape {tuple(x.shape)}")
        if x.shape[2] % 32 or x.shape[3] % 32 or min(x.shape[2:]) < 64:
            raise ValueError(f"height and width must be multiples of 32 and at least 64, got {tuple(x.shape[2:])}")

    def forward(self, x: torch.Tensor) -> dict:
        """(B, 3, H, W) RGB in [0, 1] -> {("disp", s): (B, 1, H/2**s, W/2**s)}."""
        self._check_input(x)
        return self.depth(self.encoder(x))

    def features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """X0 (the input), stem, X1..X4 and disp (scale 0) for (B, 3, H, W) RGB in [0, 1]."""
        self._check_input(x)
        feats = self.encoder(x)
        out = self.depth(feats)
        taps = dict(zip(("stem", "X1", "X2", "X3", "X4"), feats, strict=True))
        return {"X0": x, **taps, "disp": out[("disp", 0)]}


# --- files -----------------------------------------------------------------------------


def _torch_load(path: Path, device) -> dict:
    try:
        obj = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: file not found") from None
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file for the user
        raise CheckpointError(f"{path}: not a PyTorch state dict ({type(exc).__name__}: {str(exc)[:120]}); pass a Monodepth2 encoder.pth/depth.pth") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a state dict (a dict of tensors), found {type(obj).__name__}")
    return obj


def _shape(v) -> list[int]:
    return list(v.shape) if hasattr(v, "shape") else []


def load_state_checked(module: nn.Module, state: dict, path: Path, what: str,
                       ignore: tuple[str, ...] = (), optional_prefixes: tuple[str, ...] = (),
                       assign: bool = False) -> None:
    """Load ``state`` into ``module`` exactly; CheckpointError lists expected vs found keys/shapes.

    ``num_batches_tracked`` buffers may be absent (older torch); a ``module.`` prefix
    (DataParallel) is stripped; keys in ``ignore`` are skipped; parameters under
    ``optional_prefixes`` may be missing (they keep their initial values, zeros when
    ``assign``). ``assign=True`` adopts the file's tensors (as float32) instead of copying, for a
    module built on the meta device.
    """
    state = {(k[7:] if k.startswith("module.") else k): v for k, v in state.items() if k not in ignore}
    expected = module.state_dict()
    missing = [k for k in expected if k not in state and not k.endswith("num_batches_tracked")
               and not k.startswith(optional_prefixes)]
    unexpected = [k for k in state if k not in expected]
    wrong = [k for k in state if k in expected and _shape(state[k]) != _shape(expected[k])]
    if missing or unexpected or wrong:
        parts = []
        if wrong:
            parts.append("shape mismatch " + ", ".join(
                f"{k}: expected {_shape(expected[k])}, found {_shape(state[k])}" for k in wrong[:3])
                + (f" (+{len(wrong) - 3} more)" if len(wrong) > 3 else ""))
        if missing:
            parts.append(f"missing {len(missing)} keys (" + ", ".join(
                f"{k} {_shape(expected[k])}" for k in missing[:3]) + (", ..." if len(missing) > 3 else "") + ")")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} keys (" + ", ".join(
                f"{k} {_shape(state[k])}" for k in unexpected[:3]) + (", ..." if len(unexpected) > 3 else "") + ")")
        raise CheckpointError(f"{path}: not a {what}: {'; '.join(parts)}; pass the matching Monodepth2 weights file")
    for k, v in expected.items():
        if k not in state:
            if not assign:
                state[k] = v  # num_batches_tracked / optional entries keep the module's own value
            elif k.endswith("num_batches_tracked"):
                state[k] = torch.tensor(0, dtype=torch.long)
            else:
                state[k] = torch.zeros(v.shape, dtype=torch.float32)
        elif assign and state[k].is_floating_point():
            state[k] = state[k].float().contiguous()
    module.load_state_dict(state, strict=True, assign=assign)


def _encoder_layout(state: dict, path: Path) -> int:
    """ResNet depth (18, 34, 50) from an encoder state dict's keys."""
    keys = [k[7:] if k.startswith("module.") else k for k in state]
    if "encoder.conv1.weight" not in keys:
        raise CheckpointError(f"{path}: not a Monodepth2 encoder (no 'encoder.conv1.weight' among {len(keys)} keys); pass the encoder.pth of a Monodepth2 weights folder")
    bottleneck = any(k.startswith("encoder.layer1.0.conv3.") for k in keys)
    blocks = tuple(
        len({int(m.group(1)) for k in keys if (m := re.match(rf"encoder\.layer{i}\.(\d+)\.", k))})
        for i in range(1, 5)
    )
    for depth, (layout, bn) in RESNET_LAYOUTS.items():
        if layout == blocks and bn == bottleneck:
            return depth
    raise CheckpointError(f"{path}: ResNet with blocks {blocks} (bottleneck={bottleneck}) is not ResNet-18/34/50")


def _decoder_layout(state: dict) -> tuple[int, bool]:
    """(num_output_channels, uncertainty) from a depth.pth state dict."""
    state = {(k[7:] if k.startswith("module.") else k): v for k, v in state.items()}
    w = state.get("decoder.10.conv.weight")
    channels = int(w.shape[0]) if w is not None and w.ndim == 4 else 1
    uncertainty = "decoder.14.conv.weight" in state
    return channels, uncertainty


def sha256_of(paths) -> str:
    """sha256 over the bytes of ``paths`` in order (a model's identity in the cache)."""
    h = hashlib.sha256()
    for p in paths:
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def _atomic_save(obj, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def save_monodepth2(net: Monodepth2, folder, *, height: int, width: int, use_stereo: bool,
                    config: dict | None = None) -> Path:
    """Write ``encoder.pth`` (+ height, width, use_stereo) and ``depth.pth`` as Monodepth2 does.

    ``config`` (JSON-ready) goes to ``mde_config.json`` beside them. Files are replaced
    atomically. Returns the folder.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    enc = {k: v.detach().cpu() for k, v in net.encoder.state_dict().items()}
    enc.update(height=int(height), width=int(width), use_stereo=bool(use_stereo))
    _atomic_save(enc, folder / ENCODER_FILE)
    _atomic_save({k: v.detach().cpu() for k, v in net.depth.state_dict().items()}, folder / DEPTH_FILE)
    if config is not None:
        atomic_write_text(folder / CONFIG_FILE, json.dumps(config, indent=2, sort_keys=True) + "\n")
    return folder


def resolve_weights(path) -> tuple[Path, Path]:
    """(encoder.pth, depth.pth) for a weights folder or for a path to its encoder.pth."""
    path = Path(path)
    if path.is_file():
        folder = path.parent
    elif path.is_dir():
        folder = path
    else:
        raise CheckpointError(f"{path}: not found; pass a Monodepth2 weights folder (with {ENCODER_FILE} and {DEPTH_FILE}) or a `dsdtool train-mde` output folder")
    enc, dep = folder / ENCODER_FILE, folder / DEPTH_FILE
    missing = [p.name for p in (enc, dep) if not p.is_file()]
    if missing:
        raise CheckpointError(f"{folder}: missing {', '.join(missing)}; a Monodepth2 weights folder holds {ENCODER_FILE} and {DEPTH_FILE} (e.g. models/mono_640x192)")
    return enc, dep


def load_monodepth2(path, device="cpu") -> tuple[Monodepth2, dict]:
    """Build and load a Monodepth2 from a weights folder; returns (net in eval mode, meta).

    meta: height, width, use_stereo (from encoder.pth; None where absent), num_layers,
    files, sha256, config (the dsdtool mde_config.json, {} for released weights).
    """
    enc_path, dep_path = resolve_weights(path)
    enc_state = _torch_load(enc_path, "cpu")
    dep_state = _torch_load(dep_path, "cpu")
    num_layers = _encoder_layout(enc_state, enc_path)
    channels, uncertainty = _decoder_layout(dep_state)
    with torch.device("meta"):  # no random initialisation: every tensor comes from the files
        net = Monodepth2(num_layers, num_output_channels=channels, uncertainty=uncertainty)
    extras = {k: enc_state.get(k) for k in ENCODER_EXTRA_KEYS}
    load_state_checked(net.encoder, enc_state, enc_path, f"Monodepth2 ResNet-{num_layers} encoder",
                       ignore=ENCODER_EXTRA_KEYS, optional_prefixes=("encoder.fc.",), assign=True)
    load_state_checked(net.depth, dep_state, dep_path, f"Monodepth2 depth decoder (ResNet-{num_layers})",
                       assign=True)
    config = {}
    cfg_path = enc_path.parent / CONFIG_FILE
    if cfg_path.is_file():
        try:
            config = json.loads(cfg_path.read_text())
        except ValueError as exc:
            raise CheckpointError(f"{cfg_path}: not valid JSON ({exc}); delete it or retrain") from None
    net.to(device).eval()
    meta = {
        "height": None if extras["height"] is None else int(extras["height"]),
        "width": None if extras["width"] is None else int(extras["width"]),
        "use_stereo": None if extras["use_stereo"] is None else bool(extras["use_stereo"]),
        "num_layers": num_layers, "files": [str(enc_path), str(dep_path)],
        "sha256": sha256_of([enc_path, dep_path]), "config": config,
    }
    return net, meta


# --- the model bundle --------------------------------------------------------------------


def resize_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w, 3) uint8 RGB -> (height, width, 3) uint8, PIL LANCZOS as Monodepth2 does."""
    from PIL import Image

    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {image.dtype} {image.shape}")
    if image.shape[:2] == (height, width):
        return image
    return np.asarray(Image.fromarray(image).resize((width, height), Image.LANCZOS))


def image_to_input(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w, 3) uint8 RGB -> (3, height, width) float32 in [0, 1] (resized, ToTensor-like)."""
    small = resize_image(image, height, width)
    return np.ascontiguousarray(small.transpose(2, 0, 1), dtype=np.float32) / 255.0


def resize_gt(depth_m: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w) depth in metres -> (height, width) by nearest neighbour (0 = invalid kept)."""
    import cv2

    if depth_m.shape == (height, width):
        return depth_m.astype(np.float32, copy=False)
    return cv2.resize(depth_m.astype(np.float32), (width, height), interpolation=cv2.INTER_NEAREST)


def scale_intrinsics(K: np.ndarray, src_hw: tuple[int, int], height: int, width: int) -> np.ndarray:
    """K of an (h, w) image -> K of its resize to (height, width) (Monodepth2: fx, cx by W/w)."""
    sx, sy = width / src_hw[1], height / src_hw[0]
    out = np.array(K, dtype=np.float64, copy=True)
    out[0] *= sx
    out[1] *= sy
    return out


def disp_to_native_depth(disp: np.ndarray, hw: tuple[int, int], min_depth: float = MIN_DEPTH,
                         max_depth: float = MAX_DEPTH) -> np.ndarray:
    """(H, W) sigmoid disparity -> (h, w) depth: scaled disparity resized bilinearly, then 1/disp.

    The Monodepth2 evaluate_depth.py order (resize the disparity, not the depth).
    """
    import cv2

    scaled, _ = disp_to_depth(np.asarray(disp, dtype=np.float32), min_depth, max_depth)
    if scaled.shape != tuple(hw):
        scaled = cv2.resize(scaled, (int(hw[1]), int(hw[0])), interpolation=cv2.INTER_LINEAR)
    return 1.0 / scaled


@dataclass
class MDE:
    """A depth network with its preprocessing: input size, normalisation and layer names.

    The Monodepth2 family of the MDE protocol (dsdtool.models.mde): its prediction is ``disp``.
    """

    family: ClassVar[str] = "monodepth2"
    output_kind: ClassVar[str] = "disparity"
    pred_key: ClassVar[str] = "disp"
    multiple_of: ClassVar[int] = 32
    min_size: ClassVar[int] = 64
    tap_sources: ClassVar[tuple[str, ...]] = tuple(f"encoder.encoder.layer{i}" for i in range(1, 5))

    net: Monodepth2
    height: int
    width: int
    source: str
    sha256: str
    num_layers: int = 18
    use_stereo: bool | None = None
    device: str = "cpu"
    config: dict = field(default_factory=dict)
    normalisation: tuple[float, float] = (MD2_MEAN, MD2_STD)  # applied inside the encoder
    layer_names: tuple[str, ...] = FEATURE_NAMES
    min_depth: float = MIN_DEPTH
    max_depth: float = MAX_DEPTH

    @property
    def normalize(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(mean, std) per channel, applied inside the encoder."""
        return (self.normalisation[0],) * 3, (self.normalisation[1],) * 3

    def describe(self) -> dict:
        """What a cache records about this network (the MDE protocol)."""
        mean, std = self.normalize
        return {"family": self.family, "source": self.source, "sha256": self.sha256,
                "tap_sources": list(self.tap_sources), "normalize": {"mean": list(mean), "std": list(std)},
                "output_kind": self.output_kind, "pred_key": self.pred_key, "height": self.height,
                "width": self.width, "multiple_of": self.multiple_of, "num_layers": self.num_layers}

    def predict(self, x) -> torch.Tensor:
        """The MDE protocol's name for :meth:`predict_disp`."""
        return self.predict_disp(x)

    def layer_shapes(self) -> dict[str, tuple[int, int, int]]:
        """(C, H, W) of every tap at this model's resolution."""
        ch = dict(zip(("stem", "X1", "X2", "X3", "X4"), (int(c) for c in self.net.encoder.num_ch_enc), strict=True))
        ch["X0"] = 3
        return {n: (ch[n], self.height // LAYER_STRIDES[n], self.width // LAYER_STRIDES[n]) for n in FEATURE_NAMES}

    def _input(self, x) -> torch.Tensor:
        x = torch.as_tensor(x, dtype=torch.float32, device=self.device)
        if x.ndim == 3:
            x = x[None]
        if tuple(x.shape[-2:]) != (self.height, self.width):
            raise ValueError(f"input is {tuple(x.shape[-2:])}, this model takes (B, 3, {self.height}, {self.width}); use mde.prepare(image)")
        return x

    @torch.no_grad()
    def features(self, x) -> dict[str, torch.Tensor]:
        """(B, 3, H, W) RGB in [0, 1] -> {"X0", "stem", "X1".."X4", "disp" (B, 1, H, W)}."""
        self.net.eval()
        return self.net.features(self._input(x))

    @torch.no_grad()
    def predict_disp(self, x) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> (B, 1, H, W) sigmoid disparity (scale 0)."""
        self.net.eval()
        return self.net(self._input(x))[("disp", 0)]

    def prepare(self, image: np.ndarray) -> np.ndarray:
        """(h, w, 3) uint8 RGB -> (3, H, W) float32 model input (PIL LANCZOS resize)."""
        return image_to_input(image, self.height, self.width)

    def to_native_depth(self, disp: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
        """(H, W) disparity -> (h, w) depth at the ground-truth size (Monodepth2's order)."""
        return disp_to_native_depth(disp, hw, self.min_depth, self.max_depth)


def load_mde(path, device: str = "cpu") -> MDE:
    """Load a released Monodepth2 folder (encoder.pth + depth.pth) or a dsdtool checkpoint.

    Always maps to ``device`` (so GPU-saved files load on CPU). The input resolution comes
    from encoder.pth (``height``/``width``); files without it need a dsdtool mde_config.json.
    """
    try:
        torch_device = torch.device(device)
    except RuntimeError as exc:
        raise CheckpointError(f"--device: {device!r} is not a torch device ({exc})") from None
    if torch_device.type == "cuda" and not torch.cuda.is_available():
        raise CheckpointError(f"--device {device}: CUDA is not available on this machine; use --device cpu")
    net, meta = load_monodepth2(path, device)
    height = meta["height"] or meta["config"].get("height")
    width = meta["width"] or meta["config"].get("width")
    if not height or not width:
        raise CheckpointError(f"{meta['files'][0]}: no 'height'/'width' entries; Monodepth2's trainer writes them, re-save the encoder with them")
    if height % 32 or width % 32 or min(height, width) < 64:
        raise CheckpointError(f"{meta['files'][0]}: height/width {height}x{width} must be multiples of 32 and at least 64")
    return MDE(net=net, height=int(height), width=int(width), source=str(Path(path)),
               sha256=meta["sha256"], num_layers=meta["num_layers"], use_stereo=meta["use_stereo"],
               device=str(torch_device), config=meta["config"])
