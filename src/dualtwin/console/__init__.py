"""The operator console in the browser (viser): DT1's scene live, controls, readouts, a virtual stylus.

`ConsoleSession` (session.py) wraps a run: it creates the shared-memory segments the operator side and
the console share and starts the console's own process (process.py), which serves the page
(server.py: the scene in scene_model.py, one panel a page in page.py, the controls in controls.py,
who controls in arbitration.py, the page heartbeat in heartbeat.py, the token in access.py).
"""

from dualtwin.console.options import DEFAULT_CONSOLE_PORT, ConsoleOptions
from dualtwin.console.session import ConsoleSession

__all__ = ["DEFAULT_CONSOLE_PORT", "ConsoleOptions", "ConsoleSession"]
