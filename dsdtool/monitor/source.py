"""Where the monitored frames come from (``dsdtool monitor --source``).

- a folder: its images (``.png``, ``.jpg``, ``.jpeg``, ``.bmp``, ``.ppm``, ``.tif``,
  ``.tiff``, ``.webp``), sorted by name;
- a glob (``"run/*/image_02/data/*.png"``), sorted by path;
- a video file, or a camera index (``0``), read with OpenCV's ``VideoCapture``.

Each frame comes as a :class:`Frame`: its number, a name (the file, or ``video.mp4#17``) and
an RGB uint8 image, or the reason it could not be read (a damaged file mid-stream: the monitor
logs the row and goes on). A frame that is not 3-channel RGB, or that has another size than the
first, is refused or resized by :class:`FrameCheck`.
"""

from __future__ import annotations

import glob
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dsdtool.core.errors import ConfigError, DatasetError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


@dataclass
class Frame:
    """One frame of the stream."""

    index: int
    name: str
    image: np.ndarray | None  # (h, w, 3) uint8 RGB
    error: str = ""


def _read_image(path: Path) -> tuple[np.ndarray | None, str]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            mode = im.mode
            if mode not in ("RGB", "P", "RGBA", "L", "I;16", "I", "LA", "CMYK", "YCbCr"):
                return None, f"unsupported image mode {mode}"
            if mode in ("L", "I;16", "I", "LA"):
                raise ConfigError(f"{path}: a {mode} (single-channel) image; the monitor takes RGB frames - "
                                  "convert the stream to RGB")
            if mode == "RGBA" and np.asarray(im.getchannel("A")).min() < 255:
                raise ConfigError(f"{path}: an RGBA image with transparency; the monitor takes RGB frames - "
                                  "drop the alpha channel")
            return np.asarray(im.convert("RGB")), ""
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        return None, f"cannot decode {path.name}: {' '.join(str(exc).split())}"


def _image_files(spec: str) -> list[Path] | None:
    p = Path(spec)
    if p.is_dir():
        files = sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise DatasetError(f"--source {spec}: the folder holds no images ({', '.join(IMAGE_SUFFIXES)}); "
                               "pass a folder of frames, a glob, a video file or a camera index")
        return files
    if any(ch in spec for ch in "*?["):
        files = sorted(Path(q) for q in glob.glob(spec, recursive=True) if Path(q).suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise DatasetError(f"--source {spec}: the glob matches no images; quote it so the shell does not expand it")
        return files
    return None


class Source:
    """The frames of ``--source`` in order; ``len`` when known (None for a camera or a stream)."""

    def __init__(self, spec: str):
        self.spec = str(spec)
        self.files = _image_files(self.spec)
        self.capture = None
        self.camera = self.files is None and self.spec.strip().isdigit()
        if self.files is None:
            self._open_video()

    def _open_video(self) -> None:
        import cv2

        spec = self.spec
        if not self.camera:
            p = Path(spec)
            if not p.exists():
                raise DatasetError(f"--source {spec}: no such folder, file or glob; pass a folder of frames, a glob "
                                   "(quoted), a video file or a camera index")
            if p.suffix.lower() in IMAGE_SUFFIXES:
                self.files = [p]
                return
        cap = cv2.VideoCapture(int(spec) if self.camera else spec)
        if not cap.isOpened():
            what = f"camera {spec}" if self.camera else f"{spec}: OpenCV cannot open it as a video"
            raise DatasetError(f"--source {what}; check the file (ffmpeg -i) or convert it to .mp4, or pass a folder of frames")
        self.capture = cap

    @property
    def total(self) -> int | None:
        if self.files is not None:
            return len(self.files)
        if self.camera:
            return None
        import cv2

        n = int(self.capture.get(cv2.CAP_PROP_FRAME_COUNT))
        return n if n > 0 else None

    @property
    def resumable(self) -> bool:
        """Whether frame k is the same frame in a second run (not for a camera)."""
        return not self.camera

    def frames(self, start: int = 0) -> Iterator[Frame]:
        if self.files is not None:
            for i in range(start, len(self.files)):
                image, err = _read_image(self.files[i])
                yield Frame(i, str(self.files[i]), image, err)
            return
        import cv2

        cap = self.capture
        if start and not self.camera:
            cap.set(cv2.CAP_PROP_POS_FRAMES, start)
        i = start
        name = "camera" if self.camera else Path(self.spec).name
        while True:
            ok, bgr = cap.read()
            if not ok:
                return
            yield Frame(i, f"{name}#{i}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            i += 1

    def close(self) -> None:
        if self.capture is not None:
            self.capture.release()


class FrameCheck:
    """Every frame the size of the first: resized with a warning, or refused with ``strict``."""

    def __init__(self, strict: bool):
        self.strict = strict
        self.size: tuple[int, int] | None = None
        self.warned = False

    def __call__(self, frame: Frame) -> np.ndarray:
        import cv2

        img = frame.image
        if img.ndim != 3 or img.shape[2] != 3:
            raise ConfigError(f"{frame.name}: shape {img.shape}, not an RGB frame; the monitor takes (h, w, 3) frames")
        hw = img.shape[:2]
        if self.size is None:
            self.size = hw
        elif hw != self.size:
            if self.strict:
                raise ConfigError(f"{frame.name}: {hw[1]}x{hw[0]}, the stream's first frame is {self.size[1]}x{self.size[0]}; "
                                  "drop --strict to resize such frames, or make the stream one size")
            if not self.warned:
                log.warning("%s: %dx%d, the first frame is %dx%d; frames of another size are resized to it "
                            "(--strict refuses them)", frame.name, hw[1], hw[0], self.size[1], self.size[0])
                self.warned = True
            img = cv2.resize(img, (self.size[1], self.size[0]), interpolation=cv2.INTER_AREA)
        return img
