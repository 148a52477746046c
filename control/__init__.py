"""tdcr.control: driving the robot. Rigs (virtual, hardware, recorded),
controllers, sessions, recordings, reports, the rerun layer and the CLI.

Composes tdcr.calib (the model) and tdcr.tracking (the eyes).
"""

if __name__ == "control":  # pragma: no cover - exercised in a subprocess by tests/test_install.py
    # This folder was found as bare `control` (Python run from the checkout's
    # root puts the folder on sys.path). That name belongs to python-control:
    # load it from the rest of sys.path and put it in our place, so
    # `import control` means python-control wherever it is run from.
    import importlib.machinery
    import importlib.util
    import os
    import sys

    _checkout = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    _others = [p for p in sys.path if os.path.abspath(p or os.curdir) != _checkout]
    _spec = importlib.machinery.PathFinder.find_spec("control", _others)
    if _spec is None or _spec.origin is None:
        del sys.modules["control"]
        raise ModuleNotFoundError(
            "No module named 'control' (python-control); this folder is tdcr.control", name="control")
    _module = importlib.util.module_from_spec(_spec)
    sys.modules["control"] = _module
    _spec.loader.exec_module(_module)
