"""Calibrate a model on a real robot's data: ARM-Lab's one-segment robot, 30,000 samples.

Fetch the data first (`tdcr data fetch armlab`, into ./data), then run from the repository's root:

    python examples/real_data_fit.py [DATA_DIR]

It fits the default recipe on a random two thirds and scores the held-out third, as
docs/calibration.md's table does; the backbone kind is the default's choice (both kinds
cross-validated on the training samples). The printed output is in examples/real_data_fit.out.
"""

import json
import subprocess
import sys
import tempfile
from pathlib import Path

data = Path(sys.argv[1] if len(sys.argv) > 1 else "data") / "armlab-tdcr" / "Dataset.txt"
if not data.is_file():
    sys.exit(f"{data}: not found; fetch it with `tdcr data fetch armlab` (or pass the folder that holds armlab-tdcr/)")
with tempfile.TemporaryDirectory() as tmp:
    fit = Path(tmp) / "FIT.json"
    subprocess.run([sys.executable, "-m", "tdcr.control.cli", "fit", f"armlab:{data}", "--robot", "armlab_tdcr",
                    "--out", str(fit)], check=True, capture_output=True)
    result = json.loads(fit.read_text())
test, physics, choice = result["test"], result["test_physics"], result["kind_choice"]
figures = ", ".join(f"{k} {v * 1e3:.2f} mm" for k, v in sorted(choice["cv_rmse_m"].items(), key=lambda kv: kv[1]))
print(f"backbone: {choice['kind']} (cross-validated on {choice['n']} training samples: {figures})")
print(f"held-out tip RMSE {test['rmse'] * 1e3:.2f} mm on {test['n']} samples (the physics alone: "
      f"{physics['rmse'] * 1e3:.2f} mm); {100 * test['coverage_2sigma']:.0f} % of the errors within 2 sigma")
