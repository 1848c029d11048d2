"""nfrtool.backends: the registry, --method choices and what `auto` picks; the Protocols of
backends.base: each back end satisfies the one it claims, the jobs call nothing outside them, and
no back end imports another."""
from __future__ import annotations

import ast
import dataclasses
import inspect
from pathlib import Path

import pytest

from nfrtool import backends as B
from nfrtool.backends.base import Backend, MotionBackend, Target
from nfrtool.core.errors import UsageError


def _only(monkeypatch, **available: bool):
    """Make each named back end (un)available without touching the disk."""
    for name, ok in available.items():
        info = B.REGISTRY[name]
        monkeypatch.setitem(B.REGISTRY, name, dataclasses.replace(info, available=lambda m, f, ok=ok: ok))


def test_method_names_come_from_the_registry():
    assert B.method_names()[0] == "auto"
    assert set(B.method_names()[1:]) == set(B.REGISTRY)
    for cmd, pref in B.AUTO_PREFERENCE.items():
        assert pref and all(p in B.REGISTRY for p in pref), cmd


def test_auto_follows_the_preference_list(monkeypatch):
    _only(monkeypatch, **{n: True for n in B.REGISTRY})
    for cmd, pref in B.AUTO_PREFERENCE.items():
        assert B.auto_choice(cmd) == pref[0]
    first = B.AUTO_PREFERENCE["retarget"][0]
    _only(monkeypatch, **{first: False})
    assert B.auto_choice("retarget") == next(p for p in B.AUTO_PREFERENCE["retarget"] if p != first)


def test_explicit_model_means_nfr(monkeypatch):
    assert B.auto_choice("retarget", model="some.pt") == "nfr"


def test_no_back_end_available_is_a_clear_usage_error(monkeypatch):
    _only(monkeypatch, **{n: False for n in B.REGISTRY})
    with pytest.raises(UsageError, match="no back end available"):
        B.make_backend("auto", None, command="retarget")
    with pytest.raises(UsageError, match="unknown method 'magic'"):
        B.make_backend("magic")


def test_make_backend_builds_the_registered_factory(monkeypatch):
    made = []
    info = dataclasses.replace(B.REGISTRY["rig"], factory=lambda **kw: made.append(kw) or "built")
    monkeypatch.setitem(B.REGISTRY, "rig", info)
    assert B.make_backend("rig", facekit="/x") == "built"
    assert made[0]["facekit"].path == Path("/x")  # a FaceKit, made once for the choice and the back end


def test_register_adds_a_method(monkeypatch):
    monkeypatch.setattr(B, "REGISTRY", dict(B.REGISTRY))
    B.register(B.BackendInfo("null", lambda **kw: "null", lambda m, f: True, "nothing", "does nothing"))
    assert "null" in B.method_names()
    assert B.make_backend("null") == "null"


# --------------------------------------------------------------------------- the Protocols of backends.base

PKG = Path(B.__file__).resolve().parents[1]


def protocol_members(proto: type) -> set[str]:
    """The public members (methods and annotated attributes) a Protocol of backends.base names."""
    out: set[str] = set()
    for base in proto.__mro__:
        if base.__module__ == "nfrtool.backends.base":
            out |= {n for n in (*vars(base), *base.__dict__.get("__annotations__", {})) if not n.startswith("_")}
    return out


def _set_in_init(cls: type) -> set[str]:
    """Attributes ``self.<name> = ...`` assigned in ``cls.__init__``."""
    init = cls.__dict__.get("__init__")
    if init is None:
        return set()
    tree = ast.parse(inspect.cleandoc("\n" + inspect.getsource(init)))
    return {t.attr for n in ast.walk(tree) if isinstance(n, (ast.Assign, ast.AnnAssign))
            for t in (n.targets if isinstance(n, ast.Assign) else [n.target])
            if isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name) and t.value.id == "self"}


def satisfies(cls: type, proto: type) -> list[str]:
    """What ``cls`` lacks of ``proto`` (checked on the class, without building it): each method with
    every parameter the Protocol's takes; each attribute on the class or set in ``__init__``."""
    missing = []
    attrs = _set_in_init(cls)
    for m in sorted(protocol_members(proto)):
        spec = getattr(proto, m, None)
        if callable(spec):
            impl = getattr(cls, m, None)
            if not callable(impl):
                missing.append(m)
                continue
            want = [p for p in inspect.signature(spec).parameters if p != "self"]
            have = inspect.signature(impl).parameters
            if not any(p.kind is p.VAR_KEYWORD for p in have.values()):
                missing += [f"{m}({p})" for p in want if p not in have]
        elif not hasattr(cls, m) and m not in attrs:
            missing.append(m)
    return missing


def _classes():
    from nfrtool.backends.nfr import NFRBackend, NFRTarget
    from nfrtool.backends.rig import RigBackend, RigTarget
    from nfrtool.backends.transfer import TransferBackend, TransferTarget

    return {"nfr": (NFRBackend, NFRTarget, Backend), "rig": (RigBackend, RigTarget, Backend),
            "transfer": (TransferBackend, TransferTarget, MotionBackend)}


def test_every_protocol_member_has_a_one_line_docstring():
    for proto in (Backend, MotionBackend, Target):
        for m in protocol_members(proto):
            if callable(getattr(proto, m, None)):
                doc = getattr(proto, m).__doc__ or ""
                assert doc.strip() and "\n" not in doc.strip(), f"{proto.__name__}.{m}"
    assert protocol_members(MotionBackend) >= protocol_members(Backend) | {
        "carries_motion", "last_estimate", "estimate_neutral", "rig_explains", "estimate_codes", "transfer"}


@pytest.mark.parametrize("name", ["nfr", "rig", "transfer"])
def test_each_back_end_satisfies_the_protocol_it_claims(name):
    backend, target, proto = _classes()[name]
    assert satisfies(backend, proto) == [], name
    assert satisfies(target, Target) == [], name
    if proto is not MotionBackend:  # retarget takes it for a code back end (no transfer)
        assert satisfies(backend, MotionBackend) != []


def test_satisfies_sees_what_is_missing():
    class Half:
        name = "half"

        def encode(self, frames, faces):  # no batch / neutral
            return frames

    assert satisfies(Half, Backend) == ["encode(batch)", "encode(neutral)", "target"]


def test_a_transfer_back_end_instance_is_a_motion_backend():
    from nfrtool.backends.transfer import TransferBackend

    be = TransferBackend()  # nothing loaded until used
    assert isinstance(be, MotionBackend) and isinstance(be, Backend)
    from nfrtool.jobs.retarget import carries_motion

    assert carries_motion(be)


def _backend_uses(path: Path) -> list[tuple[str, str, int]]:
    """(kind, attribute, line) of every attribute read on a back end or a prepared target in ``path``:
    per function, the names bound by ``make_backend(...)`` or parameters named ``backend`` are back
    ends, names bound from ``<back end>.target(...)`` or parameters named ``rig`` are targets;
    ``getattr(backend, "x", ...)`` counts as reading ``x``."""
    out = []
    for fn in ast.walk(ast.parse(path.read_text())):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        params = {a.arg for a in (*fn.args.args, *fn.args.kwonlyargs, *fn.args.posonlyargs)}
        backends = {"backend"} & params
        targets = {"rig"} & params
        for n in ast.walk(fn):
            if isinstance(n, ast.Assign) and isinstance(n.targets[0], ast.Name):
                calls = [c for c in ast.walk(n.value) if isinstance(c, ast.Call)]
                if any(isinstance(c.func, ast.Name) and c.func.id == "make_backend" for c in calls):
                    backends.add(n.targets[0].id)
        for n in ast.walk(fn):
            if isinstance(n, ast.Assign) and isinstance(n.targets[0], ast.Name):
                if any(isinstance(c, ast.Call) and isinstance(c.func, ast.Attribute) and c.func.attr == "target"
                       and isinstance(c.func.value, ast.Name) and c.func.value.id in backends
                       for c in ast.walk(n.value)):
                    targets.add(n.targets[0].id)
        for n in ast.walk(fn):
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name):
                if n.value.id in backends:
                    out.append(("backend", n.attr, n.lineno))
                elif n.value.id in targets:
                    out.append(("target", n.attr, n.lineno))
            elif (isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id in ("getattr", "hasattr")
                  and isinstance(n.args[0], ast.Name) and n.args[0].id in backends
                  and isinstance(n.args[1], ast.Constant)):
                out.append(("backend", n.args[1].value, n.lineno))
    return out


def test_jobs_and_cli_call_nothing_on_a_back_end_outside_the_protocols():
    allowed = {"backend": protocol_members(MotionBackend), "target": protocol_members(Target)}
    seen = set()
    for path in sorted([*(PKG / "jobs").glob("*.py"), *(PKG / "cli").glob("*.py")]):
        for kind, attr, line in _backend_uses(path):
            assert attr in allowed[kind], f"{path.relative_to(PKG)}:{line}: {kind}.{attr} is in no Protocol of backends.base"
            if path.name == "retarget.py":
                seen.add(attr)
    # the scan sees what retarget.py does use (it would pass vacuously on names it misses)
    assert {"name", "encode", "target", "carries_motion", "estimate_neutral", "rig_explains", "last_estimate",
            "estimate_codes", "transfer", "deform", "blendshapes"} <= seen, seen


def test_the_scan_sees_an_attribute_outside_the_protocols(tmp_path):
    p = tmp_path / "job.py"
    p.write_text("def job(m):\n    backend = make_backend(m)\n    rig = backend.target(1, 2)\n"
                 "    return backend.rig_backend(), rig.solver, getattr(backend, 'params', None)\n")
    assert sorted(a for _, a, _ in _backend_uses(p)) == ["params", "rig_backend", "solver", "target"]


def test_back_ends_do_not_import_each_other():
    shared = {"__init__", "base", "common"}
    names = {p.stem for p in (PKG / "backends").glob("*.py")} - shared
    for p in (PKG / "backends").glob("*.py"):
        if p.stem in shared:
            continue
        for n in ast.walk(ast.parse(p.read_text())):
            mods = [n.module or ""] if isinstance(n, ast.ImportFrom) else \
                [a.name for a in n.names] if isinstance(n, ast.Import) else []
            for mod in mods:
                other = mod.split(".")[2] if mod.startswith("nfrtool.backends.") else None
                assert other is None or other not in names or other == p.stem, f"backends/{p.name} imports {mod}"
