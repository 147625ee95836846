"""The nsbc-rt command line, run as a user runs it (a real subprocess), and its shell
completion and ``python -m nsbc_rt``."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "paper-sim.toml"
SIMULATE_KEYS = {"controller", "model", "scale", "S_t", "S_f", "max_sliding_displacement_m",
                 "max_drift_m", "slid"}


def _nsbc_rt() -> list[str]:
    script = Path(sys.executable).with_name("nsbc-rt")
    if script.exists():
        return [str(script)]
    found = shutil.which("nsbc-rt")
    return [found] if found else [sys.executable, "-m", "nsbc_rt.cli"]


#: no user config and no $NSBC_RT_CONFIG: a command without --config in the repository
#: finds ./configs/paper-sim.toml (unless /etc/nsbc-rt/nsbc-rt.toml exists)
_ENV = {**{k: v for k, v in os.environ.items() if k != "NSBC_RT_CONFIG"},
        "XDG_CONFIG_HOME": tempfile.gettempdir() + "/nsbc-rt-test-no-user-config"}


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*_nsbc_rt(), *args], capture_output=True, text=True, cwd=REPO,
                          timeout=timeout, check=False, env=_ENV)


def _one_line_error(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.mark.slow
def test_the_issues_exact_simulate_invocation(record_path):
    kobe = record_path("kobe1995_jma_ns.AT2")
    proc = run("simulate", "--config", "configs/paper-sim.toml", "--record",
               str(kobe), "--scale", "0.1,0.2,0.4,0.6,0.8,1.0", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(rows) == 18
    assert all(SIMULATE_KEYS <= row.keys() for row in rows)
    pairs = {(row["controller"], row["model"]) for row in rows}
    assert pairs == {("ibc", "LM1"), ("nsbc", "LM1"), ("nsbc", "LM1.5")}
    assert sorted({row["scale"] for row in rows}) == [0.1, 0.2, 0.4, 0.6, 0.8, 1.0]
    assert all(isinstance(row["slid"], bool) for row in rows)


def test_simulate_table_and_plots_on_the_synthetic_record(tmp_path):
    proc = run("simulate", "--scale", "0.5", "--case", "nsbc:LM1", "--plots", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert "nsbc" in proc.stdout and "S_f" in proc.stdout
    pngs = list(tmp_path.glob("*.png"))
    assert pngs and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_stability_json():
    proc = run("stability", "--config", str(CONFIG), "--json")
    assert proc.returncode == 0, proc.stderr
    rows = {row["model"]: row for row in map(json.loads, proc.stdout.splitlines())}
    assert {"LM1", "LM1.5", "eq28"} <= rows.keys()
    for row in rows.values():
        assert {"model", "gain_margin_db", "phase_margin_deg", "encirclements"} <= row.keys()
        assert row["encirclements"] == 0
    assert rows["LM1.5"]["gain_margin_db"] > rows["LM1"]["gain_margin_db"]
    assert rows["LM1.5"]["phase_margin_deg"] > rows["LM1"]["phase_margin_deg"]


def test_unparseable_record_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "broken.AT2"
    bad.write_text("PEER header\nACCELERATION TIME SERIES IN UNITS OF G\n"
                   "NPTS=   4, DT=   .0100 SEC,\n 0.1 0.2 zz 0.4\n")
    line = _one_line_error(run("simulate", "--record", str(bad), "--scale", "0.1"))
    assert "broken.AT2" in line and "line 4" in line


def test_missing_record_is_one_line_exit_2(tmp_path):
    line = _one_line_error(run("simulate", "--record", str(tmp_path / "nope.AT2")))
    assert "nope.AT2" in line


def test_bad_config_is_one_line_exit_2(tmp_path):
    text = CONFIG.read_text().replace("table_mass_kg = 315.0", "table_mass_kg = -1.0")
    bad = tmp_path / "neg.toml"
    bad.write_text(text)
    line = _one_line_error(run("stability", "--config", str(bad)))
    assert "neg.toml" in line and "system.table_mass_kg" in line


def test_non_minimum_phase_model_is_refused(tmp_path):
    text = CONFIG.read_text().replace("num = [131.6, 78.96, 2.829e4]",
                                      "num = [131.6, -78.96, 2.829e4]")
    bad = tmp_path / "nmp.toml"
    bad.write_text(text)
    line = _one_line_error(run("simulate", "--config", str(bad), "--case", "nsbc:eq28",
                               "--scale", "0.1"))
    assert "non-minimum phase" in line and "eq28" in line


def test_bad_arguments_exit_2():
    proc = run("simulate", "--scale", "zero")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    proc = run("simulate", "--case", "pid:LM1")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


# --------------------------------------------------------------------------- ecosystem
def test_python_m_nsbc_rt_is_nsbc_rt():
    module = [sys.executable, "-m", "nsbc_rt"]
    for args in (["--version"], ["status", "--help"], ["--help"]):
        by_module = subprocess.run([*module, *args], capture_output=True, text=True,
                                   cwd=REPO, env=_ENV, timeout=120)
        assert by_module.returncode == 0, by_module.stderr
        assert by_module.stdout == run(*args).stdout
    bad = subprocess.run([*module, "status", "--wait", "x"], capture_output=True, text=True,
                         cwd=REPO, env=_ENV, timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("nsbc-rt status: error: ")


def _subcommands(parser, path=()):
    """Every subcommand path of an argparse parser, e.g. ("record", "inspect")."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*path, name)
                yield from _subcommands(sub, (*path, name))


@pytest.fixture(scope="module")
def completion_scripts(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("completion")
    scripts = {}
    for shell in ("bash", "zsh"):
        done = run("completion", shell)
        assert done.returncode == 0, done.stderr
        scripts[shell] = folder / f"nsbc-rt.{shell}"
        scripts[shell].write_text(done.stdout)
    return scripts


def test_bash_completion_is_valid_and_lists_every_subcommand(completion_scripts):
    from nsbc_rt.cli import build_parser

    script = completion_scripts["bash"]
    check = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    text = script.read_text()
    for path in _subcommands(build_parser()):
        assert "'/" + "/".join(path) + "'" in text, path


def _bash_complete(script: Path, *words: str) -> list[str]:
    """What the script's function offers for the command line ``words`` (last: the cursor)."""
    probe = (f"source {script}; COMP_WORDS=(nsbc-rt {' '.join(map(repr, words))}); "
             "COMP_CWORD=$((${#COMP_WORDS[@]} - 1)); _nsbc_rt; printf '%s\\n' "
             "\"${COMPREPLY[@]}\"")
    done = subprocess.run(["bash", "-c", probe], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    return done.stdout.split()


def test_bash_completion_completes(completion_scripts, tmp_path):
    script = completion_scripts["bash"]
    assert _bash_complete(script, "st") == ["stability", "start", "stop", "status"]
    assert _bash_complete(script, "record", "") == ["inspect", "convert"]
    assert _bash_complete(script, "simulate", "--kernel", "") == ["numba", "python"]
    assert _bash_complete(script, "status", "--j") == ["--json"]
    assert _bash_complete(script, "completion", "") == ["bash", "zsh"]
    (tmp_path / "rig.toml").write_text("")
    assert _bash_complete(script, "status", "--config", f"{tmp_path}/ri") == [
        f"{tmp_path}/rig.toml"]


@pytest.mark.skipif(shutil.which("zsh") is None, reason="zsh is not installed")
def test_zsh_completion_is_valid_and_completes(completion_scripts):
    script = completion_scripts["zsh"]
    check = subprocess.run(["zsh", "-n", str(script)], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    assert script.read_text().startswith("#compdef nsbc-rt\n")
    # zsh's completion builtins replaced by stubs that print what they are given
    probe = f"""
compdef() {{ print -r -- "compdef $*"; }}
_describe() {{ local -a arr; arr=("${{(@P)${{4}}}}"); print -r -- "${{(j: :)${{arr[@]%%:*}}}}"; }}
compadd() {{ shift; print -r -- "$*"; }}
_files() {{ print -r -- FILES; }}
source {script}
t() {{ words=(nsbc-rt "$@"); CURRENT=${{#words}}; _nsbc_rt; }}
t ''; t record ''; t simulate --kernel ''; t status --config ''; t status --
"""
    done = subprocess.run(["zsh", "-f", "-c", probe], capture_output=True, text=True,
                          timeout=30)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == "compdef _nsbc_rt nsbc-rt"
    assert lines[1].split()[:3] == ["simulate", "stability", "daemon"]
    assert "status" in lines[1].split() and "completion" in lines[1].split()
    assert lines[2:5] == ["inspect convert", "numba python", "FILES"]
    assert lines[5].split() == ["-h", "--help", "--config", "--json", "--wait"]
