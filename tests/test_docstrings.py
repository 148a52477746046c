"""Every public function documents its parameters (numpydoc), as python-control's docstrings_test does.

Public: named in a module's ``__all__`` (or, without one, not starting with
``_``), defined in that module, across tdcr.calib, tdcr.tracking and
tdcr.control. A parameter is documented when its name appears as an entry of
the docstring's ``Parameters`` section (``a, b : float`` documents both);
``self``/``cls`` are exempt; ``*args``/``**kwargs`` are listed with their
stars. Functions and constructors (documented in the class docstring) are
checked in full; a public method must have a docstring, and one that has a
Parameters section must list every parameter in it (methods that implement a
documented interface, like ``step`` or ``close``, may say so in one line).
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re

import pytest

PACKAGES = ("tdcr.calib", "tdcr.tracking", "tdcr.control")


def _modules():
    for pkg_name in PACKAGES:
        pkg = importlib.import_module(pkg_name)
        yield pkg
        for info in pkgutil.walk_packages(pkg.__path__, pkg_name + "."):
            yield importlib.import_module(info.name)


def _public(module):
    names = getattr(module, "__all__", None)
    if names is None:
        names = [n for n in vars(module) if not n.startswith("_")]
    for n in names:
        obj = getattr(module, n, None)
        if (inspect.isfunction(obj) or inspect.isclass(obj)) and getattr(obj, "__module__", None) == module.__name__:
            yield n, obj


def _documented(doc: str) -> set[str]:
    """Parameter names listed in a numpydoc Parameters (or Attributes, for dataclasses) section."""
    names = set()
    sections = re.findall(r"^\s*(?:Parameters|Attributes)\s*\n\s*-{3,}\s*\n(.*?)(?=^\s*[A-Z][A-Za-z ]+\s*\n\s*-{3,}\s*$|\Z)",
                          doc, re.S | re.M)
    for line in "\n".join(sections).splitlines():
        head = re.match(r"^\s{0,8}([*\w][\w*, ]*?)\s*(:|$)", line)
        if head and not line.startswith(" " * 9):
            names.update(x.strip() for x in head.group(1).split(","))
    return names


def _missing(fn, doc) -> list[str]:
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return []
    params = [p for p in sig.parameters.values() if p.name not in ("self", "cls")]
    if not params:
        return []
    listed = _documented(doc or "")
    out = []
    for p in params:
        key = {p.VAR_POSITIONAL: "*" + p.name, p.VAR_KEYWORD: "**" + p.name}.get(p.kind, p.name)
        if key not in listed and p.name not in listed:
            out.append(key)
    return out


def _cases():
    seen = set()
    for module in _modules():
        for name, obj in _public(module):
            qual = f"{module.__name__}.{name}"
            if qual in seen:
                continue
            seen.add(qual)
            if inspect.isfunction(obj):
                yield qual, obj, obj
            else:
                # a class documents its constructor's parameters in its own docstring
                init = obj.__dict__.get("__init__")
                if init is not None and not getattr(obj, "_is_protocol", False):
                    yield qual, init, obj
                for mname, meth in vars(obj).items():
                    if inspect.isfunction(meth) and not mname.startswith("_"):
                        yield f"{qual}.{mname}", meth, meth


CASES = list(_cases())


def test_the_scan_finds_the_public_api():
    names = {q for q, _, _ in CASES}
    assert "tdcr.calib.kinematics.transform_from_arc" in names or len(names) > 100
    assert "tdcr.control.rigs.base.Rig.calibrate_cameras" in names


@pytest.mark.parametrize("qual,fn,holder", CASES, ids=[c[0] for c in CASES])
def test_public_function_documents_every_parameter(qual, fn, holder):
    doc = inspect.getdoc(holder)
    assert doc, f"{qual} has no docstring"
    is_method = "." in qual[len(fn.__module__) + 1:] and holder is fn
    if is_method and not re.search(r"^\s*Parameters\s*\n\s*-{3,}", doc, re.M):
        return
    missing = _missing(fn, doc)
    assert not missing, f"{qual}: parameters not documented: {missing}"
