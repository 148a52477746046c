"""The rerun layer: every rerun call in tdcr lives here.

Algorithms return data; this module logs it (rerun-sdk pinned to 0.41: its
API moves between versions). A :class:`ReplayViz` writes one .rrd file:
``rr.save`` is set up before anything is logged, constants are logged
``static``, camera frames are subsampled, downscaled and JPEG-compressed
(raw 1280x720 frames would make the file ~2.7 MB per frame).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import rerun as rr

__all__ = ["ReplayViz"]


class ReplayViz:
    """Logs a replay: video frames, detections, marker and tip positions.

    Parameters
    ----------
    path : str or Path
        The .rrd file to write.
    marker_names : sequence of str
    image_every : int
        Log every n-th camera frame (0: none).
    image_scale : float
        Downscale factor for logged frames.
    jpeg_quality : int
    """

    def __init__(self, path, marker_names, *, image_every: int = 10, image_scale: float = 0.5,
                 jpeg_quality: int = 70, application_id: str = "tdcr_replay"):
        self.path = Path(path)
        self.names = list(marker_names)
        self.image_every, self.image_scale, self.jpeg_quality = int(image_every), float(image_scale), int(jpeg_quality)
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(self.path))  # before any log call, or early data goes nowhere
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._series: list[tuple] = []

    def log_frame(self, frame: int, t_s: float, image_bgr, uv_px, markers_base, tip, tip_std, flags: dict):
        """Log one frame.

        Parameters
        ----------
        uv_px : ndarray, shape (n_markers, 2)
            Detected centroids (px), NaN where missing.
        markers_base : ndarray, shape (n_markers, 3)
            Metric marker positions in {B} (m), NaN where missing.
        tip, tip_std : ndarray, shape (3,)
            Filtered tip and its standard deviation (m).
        flags : dict str -> bool
        """
        rec = self.rec
        rec.set_time("frame", sequence=int(frame))
        rec.set_time("time", duration=float(t_s))
        s = self.image_scale
        if image_bgr is not None and self.image_every > 0 and frame % self.image_every == 0:
            small = cv2.resize(image_bgr, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s != 1 else image_bgr
            rec.log("video/frame", rr.Image(small, color_model="BGR").compress(jpeg_quality=self.jpeg_quality))
        ok = np.all(np.isfinite(uv_px), axis=1)
        names = [n for n, o in zip(self.names, ok) if o]
        rec.log("video/detections", rr.Points2D(uv_px[ok] * s, radii=3.0, labels=names))
        okm = np.all(np.isfinite(markers_base), axis=1)
        rec.log("world/markers", rr.Points3D(markers_base[okm], radii=0.003))
        if np.all(np.isfinite(tip)):
            rec.log("world/tip", rr.Points3D(tip[None], radii=float(max(np.max(tip_std), 5e-4))))
        # time series go out in one batch at close (one chunk instead of one per frame)
        self._series.append((int(frame), float(t_s), *tip, *tip_std, float(flags.get("coasting", False))))

    def close(self):
        if self._series:
            a = np.array(self._series)
            idx = [rr.TimeColumn("frame", sequence=a[:, 0].astype(np.int64)), rr.TimeColumn("time", duration=a[:, 1])]
            for k, axis in enumerate("xyz"):
                self.rec.send_columns(f"tip/{axis}_mm", indexes=idx, columns=rr.Scalars.columns(scalars=a[:, 2 + k] * 1e3))
                self.rec.send_columns(f"tip_std/{axis}_mm", indexes=idx,
                                      columns=rr.Scalars.columns(scalars=a[:, 5 + k] * 1e3))
            self.rec.send_columns("flags/coasting", indexes=idx, columns=rr.Scalars.columns(scalars=a[:, 8]))
            self._series = []
        self.rec.flush()
        rr.disconnect(self.rec)
