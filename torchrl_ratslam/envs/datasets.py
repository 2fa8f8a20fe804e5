"""Dataset readers yielding :class:`StreamItem` streams like the tours.

* :class:`VideoOdometryDataset` - a video file (OpenCV) or a folder of images, plus an odometry CSV with a
  header and one row per frame: ``vtrans, vrot`` (required, m/s and rad/s), ``time`` (s, optional - else
  ``fps`` is used) and ``x, y, th`` (optional true pose).
* :class:`RosBagDataset` - ROS1 (``.bag``) or ROS2 bags (folder with ``metadata.yaml``) read with the
  pure-Python ``rosbags`` package: an image topic (``sensor_msgs/Image`` or ``CompressedImage``) and an
  odometry topic (``nav_msgs/Odometry``), as in OpenRatSLAM's iRat, St Lucia and New College bags. Each
  image is paired with the latest odometry message at or before it (twist.linear.x, twist.angular.z);
  odometry poses are not ground truth, so ``pose`` is None.

Example::

    >>> import tempfile, os, cv2
    >>> d = tempfile.mkdtemp()
    >>> for i in range(3):
    ...     _ = cv2.imwrite(os.path.join(d, f"{i:03d}.png"), np.full((4, 6), 10 * i, np.uint8))
    >>> with open(os.path.join(d, "odo.csv"), "w") as f:
    ...     _ = f.write("time,vtrans,vrot\\n0,0,0\\n0.5,0.2,0\\n1.0,0.2,0.1\\n")
    >>> ds = VideoOdometryDataset(d, os.path.join(d, "odo.csv"))
    >>> len(ds), [round(it.dt, 2) for it in ds]
    (3, [0.0, 0.5, 0.5])
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from .stream import StreamItem

__all__ = ["DatasetError", "RosBagDataset", "VideoOdometryDataset", "read_odometry_csv"]

_IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}


class DatasetError(ValueError):
    """A dataset cannot be read (missing file, unreadable video, missing topic, inconsistent lengths)."""


def _finish_image(img: np.ndarray, grayscale: bool, bgr: bool = True) -> np.ndarray:
    if img.ndim == 2:
        return img if grayscale else np.repeat(img[..., None], 3, axis=2)
    if img.shape[2] == 4:
        img = img[..., :3]
    if grayscale:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if bgr else cv2.COLOR_RGB2GRAY)
    return img[..., ::-1].copy() if bgr else img


def read_odometry_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of an odometry CSV as float arrays (needs a header with 'vtrans' and 'vrot')."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"odometry CSV {path} does not exist")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None:
            raise DatasetError(f"odometry CSV {path} is empty")
        names = [n.strip() for n in reader.fieldnames]
        missing = {"vtrans", "vrot"} - set(names)
        if missing:
            raise DatasetError(f"odometry CSV {path} lacks column(s) {sorted(missing)}; header: {names}")
        rows = list(reader)
    try:
        cols = {n: np.array([float(r[raw]) for r in rows]) for n, raw in zip(names, reader.fieldnames)}
    except (TypeError, ValueError) as err:
        raise DatasetError(f"odometry CSV {path} has a non-numeric value: {err}") from err
    if len(rows) == 0:
        raise DatasetError(f"odometry CSV {path} has no rows")
    return cols


class VideoOdometryDataset:
    """Frames of a video file or image folder paired row by row with an odometry CSV.

    Args:
        source: video file or folder of images (sorted by name).
        odometry_csv: CSV path (see module docstring).
        fps: frame rate used when the CSV has no 'time' column (default: the video's, else 10).
        grayscale: yield (H, W) grey images (else (H, W, 3) RGB).

    Example::

        >>> # ds = VideoOdometryDataset("tour.avi", "tour_odometry.csv"); item = next(iter(ds))
    """

    def __init__(
        self, source: str | Path, odometry_csv: str | Path, fps: float | None = None, grayscale: bool = True
    ) -> None:
        self.source = Path(source)
        self.grayscale = grayscale
        self.odo = read_odometry_csv(odometry_csv)
        n = len(self.odo["vtrans"])
        if self.source.is_dir():
            self.files = sorted(p for p in self.source.iterdir() if p.suffix.lower() in _IMAGE_EXT)
            if len(self.files) != n:
                raise DatasetError(
                    f"image folder {self.source} has {len(self.files)} images but the CSV {n} rows"
                )
            video_fps = None
        elif self.source.is_file():
            self.files = None
            cap = cv2.VideoCapture(str(self.source))
            ok = cap.isOpened()
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if ok else 0
            video_fps = cap.get(cv2.CAP_PROP_FPS) if ok else None
            ok = ok and cap.read()[0]
            cap.release()
            if not ok:
                raise DatasetError(f"video {self.source} cannot be opened or decoded by OpenCV")
            if count > 0 and count != n:
                raise DatasetError(f"video {self.source} has {count} frames but the CSV {n} rows")
        else:
            raise DatasetError(f"source {self.source} is neither a video file nor an image folder")
        if "time" in self.odo:
            self.times = self.odo["time"]
            if n > 1 and np.any(np.diff(self.times) <= 0):
                raise DatasetError("the CSV 'time' column must be strictly increasing")
        else:
            rate = fps or (video_fps if video_fps and video_fps > 0 else 10.0)
            self.times = np.arange(n) / rate
        self.dt = np.concatenate([[0.0], np.diff(self.times)])
        self.has_pose = all(k in self.odo for k in ("x", "y", "th"))

    def __len__(self) -> int:
        return int(len(self.times))

    def _frames(self) -> Iterator[np.ndarray]:
        if self.files is not None:
            for p in self.files:
                img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                if img is None:
                    raise DatasetError(f"image {p} is unreadable")
                if img.dtype != np.uint8:
                    img = (img / max(1, np.iinfo(img.dtype).max) * 255).astype(np.uint8)
                yield _finish_image(img, self.grayscale)
            return
        cap = cv2.VideoCapture(str(self.source))
        try:
            for k in range(len(self)):
                ok, img = cap.read()
                if not ok:
                    raise DatasetError(
                        f"video {self.source} ended after {k} frames; the CSV has {len(self)} rows"
                    )
                yield _finish_image(img, self.grayscale)
        finally:
            cap.release()

    def __iter__(self) -> Iterator[StreamItem]:
        for k, img in enumerate(self._frames()):
            pose = (
                (float(self.odo["x"][k]), float(self.odo["y"][k]), float(self.odo["th"][k]))
                if self.has_pose
                else None
            )
            yield StreamItem(
                image=img,
                vtrans=float(self.odo["vtrans"][k]),
                vrot=float(self.odo["vrot"][k]),
                dt=float(self.dt[k]),
                pose=pose,
                time=float(self.times[k]),
            )


def decode_image_msg(msg, grayscale: bool = True) -> np.ndarray:
    """sensor_msgs Image or CompressedImage message -> uint8 image."""
    if hasattr(msg, "encoding"):
        enc = msg.encoding.lower()
        h, w = int(msg.height), int(msg.width)
        data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
        if enc in ("mono8", "8uc1"):
            img = data.reshape(h, int(msg.step))[:, :w]
            return _finish_image(img, grayscale)
        if enc in ("mono16", "16uc1"):
            img = data.reshape(h, int(msg.step)).view(np.uint16)[:, :w]
            return _finish_image((img >> 8).astype(np.uint8), grayscale)
        chans = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}
        if enc not in chans:
            raise DatasetError(f"unsupported image encoding {msg.encoding!r}")
        img = data.reshape(h, int(msg.step))[:, : w * chans[enc]].reshape(h, w, chans[enc])
        return _finish_image(img, grayscale, bgr=enc.startswith("bgr"))
    img = cv2.imdecode(np.frombuffer(bytes(msg.data), dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"compressed image (format {getattr(msg, 'format', '?')!r}) cannot be decoded")
    return _finish_image(img, grayscale)


class RosBagDataset:
    """Images and odometry from a ROS1 or ROS2 bag (see module docstring).

    Args:
        path: ``.bag`` file (ROS1) or bag folder (ROS2).
        image_topic: e.g. '/irat_red/camera/image/compressed'. odom_topic: e.g. '/irat_red/odom'.
        grayscale: yield (H, W) grey images (else RGB).

    Example::

        >>> # ds = RosBagDataset("irat_aus_28112011.bag", "/irat_red/camera/image/compressed",
        >>> #                    "/irat_red/odom"); len(ds)
    """

    def __init__(self, path: str | Path, image_topic: str, odom_topic: str, grayscale: bool = True) -> None:
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise DatasetError(
                "RosBagDataset needs the 'rosbags' package: pip install 'torchrl-ratslam[data]'"
            ) from None

        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"bag {self.path} does not exist")
        self.grayscale = grayscale
        self.image_topic, self.odom_topic = image_topic, odom_topic
        self._store = get_typestore(Stores.ROS2_HUMBLE)
        self._reader_cls = AnyReader
        try:
            with AnyReader([self.path], default_typestore=self._store) as reader:
                topics = {c.topic: c for c in reader.connections}
                for t in (image_topic, odom_topic):
                    if t not in topics:
                        raise DatasetError(f"topic {t!r} not in bag {self.path}; available: {sorted(topics)}")
                self.n_images = sum(c.msgcount for c in reader.connections if c.topic == image_topic)
                odo = [
                    (ts, reader.deserialize(raw, con.msgtype))
                    for con, ts, raw in reader.messages(
                        [c for c in reader.connections if c.topic == odom_topic]
                    )
                ]
        except DatasetError:
            raise
        except Exception as err:  # rosbags raises its own error types for unreadable bags
            raise DatasetError(f"bag {self.path} cannot be read: {err}") from err
        if not odo:
            raise DatasetError(f"odometry topic {odom_topic!r} has no messages")
        self.odom_time = np.array([ts for ts, _ in odo], dtype=np.int64)
        self.odom_v = np.array([[m.twist.twist.linear.x, m.twist.twist.angular.z] for _, m in odo])

    def __len__(self) -> int:
        return int(self.n_images)

    def __iter__(self) -> Iterator[StreamItem]:
        with self._reader_cls([self.path], default_typestore=self._store) as reader:
            cons = [c for c in reader.connections if c.topic == self.image_topic]
            prev = None
            for con, ts, raw in reader.messages(cons):
                msg = reader.deserialize(raw, con.msgtype)
                k = max(0, int(np.searchsorted(self.odom_time, ts, side="right")) - 1)
                yield StreamItem(
                    image=decode_image_msg(msg, self.grayscale),
                    vtrans=float(self.odom_v[k, 0]),
                    vrot=float(self.odom_v[k, 1]),
                    dt=0.0 if prev is None else (ts - prev) * 1e-9,
                    pose=None,
                    time=ts * 1e-9,
                )
                prev = ts
