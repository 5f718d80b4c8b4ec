"""The haptic device loop's process stays free of numba: its load would delay the first sample, and it
adds about 0.1 s to the process's exit, which the demo's end waits for (the remote then holds the robot).
"""

import subprocess
import sys
from pathlib import Path

SRC = Path(__file__).parents[2] / "src"


def test_the_device_loop_and_its_styluses_import_no_numba():
    modules = (
        "dualtwin.haptics.device_loop, dualtwin.haptics.virtual, dualtwin.haptics.replay, "
        "dualtwin.haptics.console_stylus"
    )
    code = f"import sys; import {modules}; print('numba' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(SRC), "PATH": "/usr/bin:/bin"},
        check=True,
    )
    assert result.stdout.strip() == "False", result.stderr
