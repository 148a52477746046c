"""Video in and out: frames with timestamps, and the writer recordings use.

Reads anything OpenCV's FFMPEG backend reads. Timestamps come from a
``frames.csv`` (``frame,t_s``, written beside every recording) when one is
given, else from the container (CAP_PROP_POS_MSEC), else from index / fps.

Codecs (measured in benchmarks/bench_vision.py on rendered 1280x720 rig
frames; see :data:`CODECS` and docs/vision.md). All but H264 are written by
the pip OpenCV wheel; H264 by PyAV (its wheel's FFmpeg has libx264):

========  ==========  =====================================================
name      container   notes
========  ==========  =====================================================
FFV1      .mkv        lossless; ~1.3 MB/frame on noisy frames, slow to decode
MJPG      .avi        intra-frame JPEG (FFMPEG encoder, its default quality)
MJPG-HQ   .avi        OpenCV's own MJPEG encoder at quality 95
mp4v      .mp4        MPEG-4 part 2, inter-frame; small, least accurate
VP9       .mp4        rerun-compatible, but ~0.3 s/frame to encode
JPEG      .mjpeg      a raw MJPEG stream (concatenated JPEGs, libjpeg-turbo via
                      cv2.imencode, quality 80, 4:4:4 chroma): 3.5 ms/frame and
                      0.031 px centroid RMS at 120 kB a frame; FFMPEG reads it
                      back. The writer's default (:data:`DEFAULT_CODEC`).
H264      .mkv        x264 crf 26, 4:4:4, chroma finer than luma, no B-frames
                      (:data:`_PYAV`): 2.5-3.9 kB a frame, 0.031-0.042 px,
                      13.5 ms/frame; a replayed rig run's tip 0.016 mm from the
                      truth against JPEG's 0.020 mm. The sessions' default.
========  ==========  =====================================================
"""

from __future__ import annotations

import csv
import queue
import threading
import time
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
from tdcr.tracking.exceptions import FileFormatError, InputError

__all__ = ["VideoReader", "VideoWriter", "CODECS", "DEFAULT_CODEC", "read_frames_csv"]

# name -> (fourcc, extension, backend, quality or None); backend None: written in Python (JPEG, PyAV)
CODECS: dict[str, tuple[str, str, int | None, int | None]] = {
    "FFV1": ("FFV1", ".mkv", cv2.CAP_FFMPEG, None),
    "MJPG": ("MJPG", ".avi", cv2.CAP_FFMPEG, None),
    "MJPG-HQ": ("MJPG", ".avi", cv2.CAP_OPENCV_MJPEG, 95),
    "mp4v": ("mp4v", ".mp4", cv2.CAP_FFMPEG, None),
    "VP9": ("vp09", ".mp4", cv2.CAP_FFMPEG, None),
    "JPEG": ("", ".mjpeg", None, 80),
    "H264": ("", ".mkv", None, None),
}

# Codecs written through PyAV: name -> (encoder, pixel format, encoder options). OpenCV reads them back.
_PYAV: dict[str, tuple[str, str, dict[str, str]]] = {
    # x264, chosen by measurement (benchmarks/bench_vision.py, docs/vision.md): 4:4:4 chroma, since colour is
    # what the centroid weights use, and the chroma coded finer than the luma (chroma-qp-offset -12: at crf 23
    # without it 0.089 px centroid RMS, with it 0.03 px). aq-mode=0: adaptive quantisation moves bits from
    # high-contrast blocks, the markers, to flat ones (0.068 -> 0.049 px at crf 18). No B-frames, so frames
    # decode in display order and a cut file is an exact prefix. crf 26 rather than 22-24: the size has a
    # cliff where the chroma quantiser gets fine enough to code the sensor noise (crf 24: 12-18 kB a frame at
    # 2 DN noise, 98 kB at 3 DN; crf 26: 3.8 and 17 kB). veryfast: its mb-tree codes the static wall once.
    # me=dia, subme=0, weightp=0, rc-lookahead=5: the cheaper searches of the faster presets (sub-pixel
    # motion search off: the wall is static, the markers move a few pixels a frame) with veryfast's mb-tree
    # kept, for less encoding CPU at the same size and within the replayed tip's target
    # (benchmarks/bench_runloop.py, docs/vision.md).
    "H264": ("libx264", "yuv444p", {"crf": "26", "preset": "veryfast",
                                    "x264-params": "aq-mode=0:chroma-qp-offset=-12:bframes=0:me=dia:subme=0:"
                                                   "weightp=0:rc-lookahead=5"}),
}

#: The writer's default: fast to encode (3.5 ms a frame, within the virtual rig's 6.7 ms budget at 5x real
#: time and 30 frames/s). Sessions record H264 (control/session.py's SessionOptions.codec): 35x smaller,
#: 4x the encoding CPU. Measured in benchmarks/bench_vision.py; table in docs/vision.md.
DEFAULT_CODEC = "JPEG"


def read_frames_csv(path) -> np.ndarray:
    """Timestamps (s) from a ``frames.csv`` with columns ``frame,t_s``, indexed by frame.

    Parameters
    ----------
    path : str or Path
        The ``frames.csv``.

    Returns
    -------
    ndarray, (max frame + 1,)
        t_s of each frame; NaN for frames without a row.

    Raises
    ------
    FileFormatError
        Missing file, a header without ``frame,t_s``, or a value that is not a number.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(p, None, "no such frames.csv")
    frames, ts = [], []
    try:
        with p.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames is None or not {"frame", "t_s"} <= set(reader.fieldnames):
                raise FileFormatError(p, "header", f"expected columns frame,t_s; got {reader.fieldnames}")
            for line, row in enumerate(reader, start=2):
                try:
                    frames.append(int(row["frame"]))
                    ts.append(float(row["t_s"]))
                except (TypeError, ValueError):
                    raise FileFormatError(p, "frame/t_s", f"not a number: {row}", line=line) from None
                _check_frame_row(p, line, frames, ts)
    except UnicodeDecodeError as e:
        raise FileFormatError(p, None, f"not a UTF-8 text file (byte {e.start})") from None
    out = np.full(max(frames) + 1 if frames else 0, np.nan)
    out[frames] = ts
    return out


#: Highest frame index a frames.csv may name: a day at 120 fps. (3e8 would allocate 2.4 GB of timestamps.)
MAX_FRAME_INDEX = 10_368_000


def _check_frame_row(p, line, frames, ts) -> None:
    """The row just read: a frame index in range and after the previous one, a finite time after the previous one."""
    f, t = frames[-1], ts[-1]
    if not 0 <= f <= MAX_FRAME_INDEX:
        raise FileFormatError(p, "frame", f"expected an index 0 .. {MAX_FRAME_INDEX}, got {f}", line=line)
    if not np.isfinite(t):
        raise FileFormatError(p, "t_s", f"expected a finite time (s), got {t}", line=line)
    if len(frames) > 1 and f <= frames[-2]:
        raise FileFormatError(p, "frame", f"frame {f} after frame {frames[-2]}: expected increasing, unique "
                              "frame indices", line=line)
    if len(ts) > 1 and t <= ts[-2]:
        raise FileFormatError(p, "t_s", f"{t} s after {ts[-2]} s: expected strictly increasing times "
                              "(a duplicate or a step back)", line=line)


class VideoReader:
    """Iterate over ``(index, t_s, frame_bgr)`` of a video file.

    Times are the container's presentation timestamps (variable frame rates
    as phones and webcams record them), unless a ``frames.csv`` is given;
    frames are turned upright by the container's rotation metadata
    (``rotation_deg``, clockwise). Decodes what OpenCV's FFMPEG build decodes (4:2:0
    and 4:4:4 H.264, H.265, VP9, MJPEG, FFV1, ...).

    Parameters
    ----------
    path : str or Path
    frames_csv : str or Path or None
        Per-frame timestamps; without it they come from the container.
    prefetch : int
        Frames decoded ahead in a background thread (0: decode in the caller).

    Raises
    ------
    FileFormatError
        The file is missing, cannot be opened or has no decodable frame.
    """

    def __init__(self, path, frames_csv=None, *, prefetch: int = 0):
        self.prefetch = int(prefetch)
        self.path = Path(path)
        if not self.path.is_file():
            raise FileFormatError(self.path, None, "no such video file")
        self._cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not self._cap.isOpened():
            raise FileFormatError(self.path, None, "OpenCV cannot open this as a video")
        ok, first = self._cap.read()
        if not ok or first is None:
            self._cap.release()
            raise FileFormatError(self.path, None, "no decodable frame (corrupt or empty video)")
        self._first = first
        # decoded as BGR always; a grayscale source gives three equal channels (a flat black frame is not one)
        self.grayscale = bool(first.ndim == 2 or (np.array_equal(first[..., 0], first[..., 1])
                                                   and np.array_equal(first[..., 1], first[..., 2])
                                                   and first.max() != first.min()))
        # the container's display rotation, clockwise degrees (a phone's display matrix); FFMPEG applies
        # it, so frames arrive upright and width/height are the displayed ones
        self.rotation_deg = int(round(self._cap.get(cv2.CAP_PROP_ORIENTATION_META) or 0)) % 360
        self.fps = float(self._cap.get(cv2.CAP_PROP_FPS)) or 30.0
        self.width, self.height = first.shape[1], first.shape[0]
        n = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.frame_count = n if n > 0 else None
        self._times = read_frames_csv(frames_csv) if frames_csv is not None else None
        self._started = False

    def __len__(self):
        return self.frame_count or 0

    def _t(self, i, pos_ms):
        if self._times is not None and i < len(self._times) and np.isfinite(self._times[i]):
            return float(self._times[i])
        if pos_ms is not None and pos_ms >= 0 and (i == 0 or pos_ms > 0):
            return pos_ms / 1000.0
        return i / self.fps

    def _frames(self):
        i, frame = 0, self._first
        cap = self._cap
        try:
            while frame is not None:
                # POS_MSEC after a read is the timestamp of the frame just read
                yield i, self._t(i, cap.get(cv2.CAP_PROP_POS_MSEC)), frame
                ok, frame = cap.read()
                if not ok:
                    break
                i += 1
        finally:
            cap.release()

    def __iter__(self):
        if self._started:
            raise InputError("a VideoReader can be iterated once; open a new one")
        self._started = True
        if self.prefetch <= 0:
            yield from self._frames()
            return
        # decode in a thread (OpenCV releases the GIL while decoding), so
        # decoding the next frame overlaps with tracking this one
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()
        end = object()

        def work():
            try:
                for item in self._frames():
                    while not stop.is_set():
                        try:
                            q.put(item, timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    if stop.is_set():
                        return
            finally:
                q.put(end)

        th = threading.Thread(target=work, name="VideoReader", daemon=True)
        th.start()
        try:
            while (item := q.get()) is not end:
                yield item
        finally:
            stop.set()
            while th.is_alive():
                try:
                    q.get_nowait()
                except queue.Empty:
                    th.join(0.05)

    def close(self):
        """Release the decoder (iteration releases it too when it ends)."""
        self._cap.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _JpegStream:
    """A raw MJPEG stream: one baseline JPEG per frame, appended (what FFMPEG's mjpeg demuxer reads).

    Each frame is written whole with one ``write`` call, so a killed process
    leaves every complete frame readable.
    """

    def __init__(self, path: Path, quality: int):
        self._f = path.open("wb")
        # 4:4:4 chroma: the centroid weights are colour, and 4:2:0 subsampling
        # costs more accuracy than quality buys (bench: 0.032 px at q80 4:4:4,
        # 0.049 px at q90 4:2:0, 0.044 px for FFMPEG's MJPG)
        self._params = [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                        cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]

    def isOpened(self):  # noqa: N802 - the cv2.VideoWriter interface
        return not self._f.closed

    def write(self, frame):
        ok, buf = cv2.imencode(".jpg", frame, self._params)
        if not ok:
            raise FileFormatError(Path(self._f.name), None, "JPEG encoding failed")
        self._f.write(buf.tobytes())
        self._f.flush()

    def release(self):
        if not self._f.closed:
            self._f.close()


class _PyAVStream:
    """A PyAV-encoded stream in Matroska, one encoder thread (the rig runs one writer per camera).

    Matroska rather than MP4: an MP4 is unreadable until its index is written
    at close, where a Matroska file reads up to its last complete cluster.
    Every frame is its own cluster (``cluster_time_limit`` 0, a few bytes each)
    and is flushed to the file when muxed, so a killed writer loses only the
    frames still in the encoder's lookahead (under 20; tests/test_video.py).
    """

    def __init__(self, path: Path, fps: float, size, name: str, options=None):
        import av  # PyAV: imported only by the codecs that need it

        encoder, pix_fmt, defaults = _PYAV[name]
        options = {**defaults, **(options or {})}
        self._av = av
        try:
            self._c = av.open(str(path), "w", format="matroska",
                              container_options={"cluster_time_limit": "0", "flush_packets": "1"})
            self._s = self._c.add_stream(encoder, rate=Fraction(float(fps)).limit_denominator(1001))
        except (OSError, av.FFmpegError) as e:
            raise FileFormatError(path, None, f"PyAV cannot write {name} here: {e}") from None
        self._s.width, self._s.height = int(size[0]), int(size[1])
        self._s.pix_fmt = pix_fmt
        self._s.options = dict(options)
        self._s.codec_context.thread_count = 1
        self._i = 0

    def isOpened(self):  # noqa: N802 - the cv2.VideoWriter interface
        return self._c is not None

    def write(self, frame):
        vf = self._av.VideoFrame.from_ndarray(frame, format="bgr24")
        vf.pts = self._i  # in the stream's time base, 1 / fps
        self._i += 1
        for pk in self._s.encode(vf):
            self._c.mux(pk)

    def release(self):
        if self._c is None:
            return
        try:
            for pk in self._s.encode(None):  # the frames still in the encoder's lookahead
                self._c.mux(pk)
        finally:
            self._c.close()
            self._c = None


class VideoWriter:
    """Write BGR frames with one of :data:`CODECS`.

    Parameters
    ----------
    path : str or Path
        The extension should match the codec's container (see :data:`CODECS`).
    fps : float
    size : (width, height)
    codec : str
        A key of :data:`CODECS`.
    threaded : bool
        Encode in a background thread; frames must not be modified after ``write``.
    queue_size : int
        Frames the threaded writer holds before ``write`` blocks.
    encoder_options : dict, optional
        Encoder settings over the codec's own (PyAV codecs only, e.g. ``{"preset": "superfast"}`` for H264);
        for measurements, since the defaults are the measured choice.
    """

    def __init__(self, path, fps: float, size, codec: str = DEFAULT_CODEC, *, threaded: bool = False,
                 queue_size: int = 8, encoder_options: dict | None = None):
        if codec not in CODECS:
            raise InputError(f"unknown codec {codec!r}; choose one of {sorted(CODECS)}")
        if encoder_options and codec not in _PYAV:
            raise InputError(f"encoder_options apply to {sorted(_PYAV)}, not {codec}")
        fourcc, ext, backend, quality = CODECS[codec]
        self.path = Path(path)
        if self.path.suffix.lower() != ext:
            raise InputError(f"codec {codec} writes {ext} files, got {self.path.name}")
        if not self.path.parent.is_dir():
            raise FileFormatError(self.path, None, f"the folder {self.path.parent} does not exist")
        self.size = (int(size[0]), int(size[1]))
        self.codec = codec
        if codec == "JPEG":
            self._w = _JpegStream(self.path, quality)
        elif codec in _PYAV:
            self._w = _PyAVStream(self.path, fps, self.size, codec, encoder_options)
        else:
            self._w = cv2.VideoWriter(str(self.path), backend, cv2.VideoWriter_fourcc(*fourcc), float(fps), self.size)
            if not self._w.isOpened():
                raise FileFormatError(self.path, None, f"OpenCV cannot write {codec} here")
            if quality is not None:
                self._w.set(cv2.VIDEOWRITER_PROP_QUALITY, quality)
        self.frames = 0
        #: CPU and wall seconds spent encoding (in the encoder's own thread when threaded)
        self.encode_times = [0.0, 0.0]
        self._q = None
        self._error: BaseException | None = None
        if threaded:
            # encode in a thread (OpenCV releases the GIL while encoding): the
            # caller renders or simulates the next frame meanwhile
            self._q = queue.Queue(maxsize=queue_size)
            self._thread = threading.Thread(target=self._work, name="VideoWriter", daemon=True)
            self._thread.start()

    def _encode(self, f):
        c0, w0 = time.thread_time(), time.perf_counter()
        self._w.write(f)
        self.encode_times[0] += time.thread_time() - c0
        self.encode_times[1] += time.perf_counter() - w0

    def _work(self):
        while (f := self._q.get()) is not None:
            try:
                self._encode(f)
            except BaseException as e:  # reported to the caller on its next write or close
                self._error = e

    def write(self, frame_bgr) -> None:
        """Append one (height, width, 3) uint8 BGR frame (the writer keeps a reference until encoded)."""
        f = np.asarray(frame_bgr)
        if f.shape != (self.size[1], self.size[0], 3) or f.dtype != np.uint8:
            raise InputError(f"frame must be ({self.size[1]}, {self.size[0]}, 3) uint8, got {f.shape} {f.dtype}")
        if self._error is not None:
            raise self._error
        if self._q is not None:
            self._q.put(f)
        else:
            self._encode(f)
        self.frames += 1

    def close(self) -> None:
        """Encode what is queued, finish the file, and raise an error the encoder thread met."""
        if self._q is not None:
            self._q.put(None)
            self._thread.join()
            self._q = None
        self._w.release()
        if self._error is not None:
            raise self._error

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
