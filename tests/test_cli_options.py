"""The shared CLI options (nfrtool/cli/options.py): one spelling, one help text, one behaviour everywhere."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from nfrtool.cli import cli
from nfrtool.cli.options import FACEKIT_HELP


def _commands(group: click.Group = cli, prefix: tuple[str, ...] = ()):
    """(name path, command) for every leaf command."""
    for name, cmd in group.commands.items():
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, (*prefix, name))
        else:
            yield (*prefix, name), cmd


COMMANDS = dict(_commands())


def _option(cmd: click.Command, long: str) -> click.Option | None:
    return next((p for p in cmd.params if isinstance(p, click.Option) and long in p.opts), None)


def test_every_output_is_dash_o_out():
    """Every command that writes a mesh, folder or file takes -o/--out; the old --output still works, unlisted."""
    writers = [n for n, c in COMMANDS.items() if _option(c, "--out") or _option(c, "--output")]
    assert len(writers) >= 14, writers
    for name, cmd in COMMANDS.items():
        opt = _option(cmd, "--out")
        if opt is None:
            assert _option(cmd, "--output") is None, name
            continue
        assert "-o" in opt.opts and "--output" in opt.opts, (name, opt.opts)
        help_text = CliRunner().invoke(cli, [*name, "--help"]).output
        assert "-o, --out" in help_text and "--output" not in help_text, name


def test_output_alias_works(tmp_path):
    r = CliRunner().invoke(cli, ["-q", "demo", "--output", str(tmp_path / "d"), "--no-model"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "d").is_dir()


def test_facekit_declared_once():
    """One --facekit: same help everywhere, $NFRTOOL_FACEKIT as its default on every command that takes it."""
    takers = {n: _option(c, "--facekit") for n, c in COMMANDS.items() if _option(c, "--facekit")}
    for must in [("train",), ("eval",), ("data", "ict"), ("data", "export"), ("ict", "export"), ("standardize",),
                 ("retarget",), ("encode",), ("rig",), ("animate",), ("blendshapes",)]:
        assert must in takers, must
    for name, opt in takers.items():
        assert opt.help == FACEKIT_HELP, name
        assert opt.envvar == "NFRTOOL_FACEKIT", name


@pytest.mark.parametrize("args", [["data", "ict"], ["train", "--steps", "1"], ["ict", "export"],
                                  ["eval", "--data", "."]])
def test_facekit_env_var_is_read(args, tmp_path, monkeypatch):
    """train, eval and data ict used to ignore $NFRTOOL_FACEKIT: a fake FaceKit there is now what they report."""
    fake = tmp_path / "fake_facekit"
    (fake / "FaceXModel").mkdir(parents=True)
    monkeypatch.setenv("NFRTOOL_FACEKIT", str(fake))
    if args[0] == "eval":  # eval reads the FaceKit after the dataset: check the value reaches the library
        import nfrtool.nn.evaluate as E
        from nfrtool.core.errors import NfrError

        def evaluate(*a, facekit=None, **k):
            raise NfrError("the FaceKit eval was given", facekit)

        monkeypatch.setattr(E, "evaluate", evaluate)
        r = CliRunner().invoke(cli, ["-q", *args])
        assert r.exit_code == 1 and f"{fake}: the FaceKit eval was given" in r.output, r.output
        return
    out = [] if args[0] == "eval" else ["-o", str(tmp_path / "out" / ("x.obj" if args[0] == "ict" else "o"))]
    r = CliRunner().invoke(cli, ["-q", *args, *out])
    assert r.exit_code == 1, r.output
    assert "fake_facekit" in r.output and "ICT-FaceKit" in r.output, r.output
    assert not (tmp_path / "out").exists()


ORIENTED = [("retarget",), ("encode",), ("rig",), ("animate",), ("blendshapes",), ("standardize",), ("demo",)]


@pytest.mark.parametrize("name", ORIENTED)
def test_front_up_on_every_standardizing_command(name):
    cmd = COMMANDS[name]
    for long in ("--front", "--up"):
        assert _option(cmd, long) is not None, (name, long)


@pytest.mark.parametrize("name,func", [("retarget", "retarget"), ("encode", "encode"), ("rig", "rig_frames"),
                                       ("blendshapes", "blendshapes")])
def test_front_up_reach_the_library(name, func, tmp_path, monkeypatch):
    import nfrtool.jobs.retarget as R

    seen = {}
    monkeypatch.setattr(R, func, lambda *a, **k: seen.update(k) or {"summary": "ok"})
    (tmp_path / "m.obj").write_text("v 0 0 0\n")
    args = {"retarget": ["retarget", "m.obj", "m.obj", "-o", "o"], "encode": ["encode", "m.obj", "-o", "w.csv"],
            "rig": ["rig", "m.obj", "--set", "jawOpen=1", "-o", "o.obj"], "blendshapes": ["blendshapes", "m.obj",
                                                                                        "-o", "b"]}[name]
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(cli, ["-q", *args, "--front", "-y", "--up", "z", "--units", "mm"])
    assert r.exit_code == 0, r.output
    from nfrtool.standardize.axes import Pose

    opts = seen["options"]  # one JobOptions, its axes checked once at the edge
    assert (opts.pose, opts.units) == (Pose("-y", "+z"), "mm")


def test_method_choices_come_from_the_registry():
    from nfrtool.backends import METHODS

    for name in [("retarget",), ("encode",), ("rig",), ("animate",), ("blendshapes",)]:
        assert tuple(_option(COMMANDS[name], "--method").type.choices) == tuple(METHODS), name


def test_repeatable_arkit_says_one_file_per_flag():
    for name in [("train",), ("data", "ict")]:
        opt = _option(COMMANDS[name], "--arkit")
        assert opt.multiple and "one file per flag" in opt.help, name


def test_json_option_is_the_same_everywhere():
    helps = {_option(c, "--json").help for c in COMMANDS.values() if _option(c, "--json")}
    assert helps == {"Also write a machine-readable JSON report to this file."}


def test_python_dash_m_and_light_import():
    """``python -m nfrtool.cli`` works (torchrun uses it) and importing the CLI loads no torch."""
    r = subprocess.run([sys.executable, "-m", "nfrtool.cli", "--version"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "nfrtool" in r.stdout, r.stderr
    code = "import sys, nfrtool.cli; print('torch' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "False", r.stdout + r.stderr


def test_no_old_cli_modules():
    pkg = Path(__import__("nfrtool").__file__).parent
    assert not list(pkg.glob("cli_*.py")) and not (pkg / "cli.py").exists()


def test_verbose_traceback_for_errors_found_while_parsing(tmp_path):
    """A missing input file is found while the options are parsed: still exit 1, one error line, and --verbose
    adds the traceback there too."""
    args = ["rig", str(tmp_path / "t.obj"), "--weights", str(tmp_path / "none.csv"), "-o", str(tmp_path / "o")]
    (tmp_path / "t.obj").write_text("v 0 0 0\n")
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 1 and r.output.strip() == f"error: {tmp_path / 'none.csv'}: no such file", r.output
    r = CliRunner().invoke(cli, ["--verbose", *args])
    assert r.exit_code == 1 and "Traceback" in r.output and "error: " in r.output


def test_every_output_option_is_checked_before_work():
    """Every option naming something the command writes uses OutputPath (checked writable while parsing)."""
    from nfrtool.cli.options import OutputPath

    outputs = {"--out", "--json", "--codes", "--sheet", "--heatmaps"}
    seen = 0
    for name, cmd in COMMANDS.items():
        for p in cmd.params:
            if isinstance(p, click.Option) and outputs & set(p.opts):
                assert isinstance(p.type, OutputPath), (name, p.opts)
                seen += 1
    assert seen >= 30
