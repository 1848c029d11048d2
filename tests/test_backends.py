"""nfrtool.backends: the registry, --method choices and what `auto` picks."""
from __future__ import annotations

import dataclasses

import pytest

from nfrtool import backends as B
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
    assert made[0]["facekit"] == "/x"


def test_register_adds_a_method(monkeypatch):
    monkeypatch.setattr(B, "REGISTRY", dict(B.REGISTRY))
    B.register(B.BackendInfo("null", lambda **kw: "null", lambda m, f: True, "nothing", "does nothing"))
    assert "null" in B.method_names()
    assert B.make_backend("null") == "null"
