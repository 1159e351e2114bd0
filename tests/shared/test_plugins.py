"""EAMP_PLUGINS: an out-of-tree module registers a backend before the service looks it up."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from shared.plugins import PluginError, load_plugins, plugin_names

ROOT = Path(__file__).resolve().parents[2]

GATE = """
from services.trigger.backends import register_backend
from services.trigger.backends.base import GateBackend, GateResult


class Always(GateBackend):
    name = "always-on"

    async def evaluate(self, clip):
        return GateResult(bit=True, description="plugin says so")


register_backend("always-on", lambda settings: Always())
"""


def test_a_plugin_module_registers_a_gate_backend(tmp_path, monkeypatch) -> None:
    import services.trigger.backends as gates
    from services.trigger.backends import build_backend, known_backends
    from services.trigger.settings import TriggerSettings

    monkeypatch.setattr(gates, "_EXTRA", dict(gates._EXTRA))  # the registration is undone
    monkeypatch.setitem(sys.modules, "eamp_test_gate_plugin", None)
    del sys.modules["eamp_test_gate_plugin"]  # (and the import forgotten after the test)
    (tmp_path / "eamp_test_gate_plugin.py").write_text(GATE, encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    env = {"EAMP_PLUGINS": " eamp_test_gate_plugin , "}
    assert plugin_names(env) == ["eamp_test_gate_plugin"]
    assert "always-on" not in known_backends()
    assert load_plugins(env) == ["eamp_test_gate_plugin"]
    assert "always-on" in known_backends()
    assert build_backend("always-on", TriggerSettings()).name == "always-on"


def test_a_plugin_that_does_not_import_is_named(tmp_path, monkeypatch) -> None:
    (tmp_path / "eamp_test_broken_plugin.py").write_text("raise RuntimeError('boom')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(PluginError, match=r"'eamp_test_broken_plugin'.*RuntimeError: boom"):
        load_plugins({"EAMP_PLUGINS": "eamp_test_broken_plugin"})
    assert load_plugins({}) == []


@pytest.mark.parametrize("service", ["world", "trigger", "strategy", "controller"])
def test_every_service_refuses_to_start_without_its_plugins(service, zenoh_env) -> None:
    env = dict(zenoh_env, EAMP_PLUGINS="eamp_no_such_plugin")
    proc = subprocess.run(
        [sys.executable, "-m", f"services.{service}"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "error: EAMP_PLUGINS: module 'eamp_no_such_plugin' did not import" in proc.stderr


def test_a_plugin_beside_the_user_is_found_last_when_the_path_has_no_working_directory(
    tmp_path, monkeypatch
) -> None:
    # the console script's sys.path starts with its bin directory, not the working one
    import os

    from shared.plugins import source_file

    (tmp_path / "eamp_beside.py").write_text("LOADED = True\n", encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", os.getcwd())])
    assert source_file("eamp_beside") == str(tmp_path / "eamp_beside.py")  # bench digests
    assert sys.path[-1] == str(tmp_path)
    monkeypatch.setattr(sys, "path", sys.path[:-1])
    monkeypatch.delitem(sys.modules, "eamp_beside", raising=False)
    assert load_plugins({"EAMP_PLUGINS": "eamp_beside"}) == ["eamp_beside"]
    assert sys.modules["eamp_beside"].LOADED and sys.path[-1] == str(tmp_path)
    monkeypatch.delitem(sys.modules, "eamp_beside")


def test_a_plugin_named_like_an_installed_module_is_named_in_a_warning(
    tmp_path, monkeypatch, capsys
) -> None:
    # the working directory is searched last: its `colorsys.py` loses to the stdlib's
    import os

    (tmp_path / "colorsys.py").write_text("MINE = True\n", encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", os.getcwd())])
    assert load_plugins({"EAMP_PLUGINS": "colorsys"}) == ["colorsys"]
    err = capsys.readouterr().err
    assert f"not {tmp_path / 'colorsys.py'} in the working directory" in err
    assert "rename yours" in err and not hasattr(sys.modules["colorsys"], "MINE")
