"""Shared test fixtures: where the real datasets live.

CI has ``../shared/data`` beside the checkout; a git worktree nested one level
deeper (``WORKSPACE/wt/NAME``) finds it one parent further up, so the parents
are searched.
"""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = next((p / "shared" / "data" for p in ROOT.parents if (p / "shared" / "data").is_dir()),
            ROOT.parent / "shared" / "data")
