"""Regenerate the showcase: datasets/demo_session and the README's pictures, from one command.

    python benchmarks/showcase.py

runs a seed-0 quick session with video (no rerun file: it would not fit in the repository) into a
temporary folder, keeps its cameras, excitation, fit, report and three test runs (not the task
rounds' recordings, 10 MB), then replaces datasets/demo_session with it and copies its trajectories.png and
errors.png and one camera frame (from the closed loop's video) into docs/images/. It works on the
existing folder: the old demo is replaced only once the new one is complete.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "datasets" / "demo_session"
IMAGES = ROOT / "docs" / "images"


def main() -> int:
    with tempfile.TemporaryDirectory(dir=DEMO.parent) as tmp:
        new = Path(tmp) / "demo_session"
        # the excitation's video too: the demo is where tdcr markers learn and tdcr replay are tried first
        subprocess.run([sys.executable, "-m", "tdcr.control.cli", "session", "--quick", "--no-rerun", "--video-runs",
                        "all", "--out", str(new)], check=True)
        (new / ".tdcr.lock").unlink(missing_ok=True)
        # the command as a user in the repository would type it, not the temporary folder's absolute path
        (new / "command.txt").write_text("tdcr session --quick --no-rerun --video-runs all --out datasets/demo_session\n")
        for exc in new.glob("excitation_task_*"):
            shutil.rmtree(exc)      # the task rounds' recordings (fit.json keeps what they taught): 10 MB
        old = Path(tmp) / "old"
        if DEMO.exists():
            DEMO.rename(old)
        new.rename(DEMO)
    IMAGES.mkdir(parents=True, exist_ok=True)
    for name in ("trajectories.png", "errors.png"):
        shutil.copyfile(DEMO / name, IMAGES / name)
    video = sorted((DEMO / "closed_loop").glob("video_cam0.*"))[0]
    cap = cv2.VideoCapture(str(video))
    cap.set(cv2.CAP_PROP_POS_FRAMES, 120)
    ok, frame = cap.read()
    if ok:
        cv2.imwrite(str(IMAGES / "camera0.jpg"), frame, [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"wrote {DEMO} and {IMAGES}/trajectories.png, errors.png, camera0.jpg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
