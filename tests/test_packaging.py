"""The distribution: one top-level package, its data files and its entry points.

The fast tests read ``pyproject.toml`` against the tree.  The slow ones build the
wheel (``pip wheel --no-deps``) from a copy of the sources, read it, install it
with its dependencies in a fresh virtual environment outside the repository and
use the installed package from a folder outside the repository.  The fresh
environment's dependencies are pinned to the versions installed where the tests
run (``pip freeze``) and installed as binary wheels by pip from the package index
(or its cache); this takes 25-50 s on the development machine, the whole file
40-90 s.  Everything is built in one temporary folder, removed afterwards.
"""

from __future__ import annotations

import ast
import configparser
import fnmatch
import json
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
import tomllib
import venv
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
PACKAGE_DIR: dict[str, str] = SETUPTOOLS["package-dir"]
#: the entry point groups of the distribution, console scripts included
ENTRY_POINTS: dict[str, dict[str, str]] = {
    **PYPROJECT["project"]["entry-points"],
    "console_scripts": PYPROJECT["project"]["scripts"],
}
TOP_LEVEL = "nsbc_rt"
DBC = "nsbc_rt/drivers/can/nsbc_table.dbc"
SCHEMAS = "nsbc_rt/service/schemas"


def package_folder(package: str) -> Path:
    """The folder of ``package`` in the tree, through ``package-dir`` (longest prefix)."""
    prefix = max((p for p in PACKAGE_DIR if package == p or package.startswith(p + ".")),
                 key=len)
    rest = package[len(prefix):].lstrip(".")
    return ROOT.joinpath(PACKAGE_DIR[prefix], *rest.split(".") if rest else ())


def tree_packages() -> dict[str, Path]:
    """Every folder of the mapped roots that holds an ``__init__.py``, by package name."""
    return {".".join([package, *init.parent.relative_to(ROOT / folder).parts]): init.parent
            for package, folder in PACKAGE_DIR.items()
            for init in (ROOT / folder).rglob("__init__.py")}


def _is_source_junk(path: Path) -> bool:
    return "__pycache__" in path.parts or path.suffix in (".pyc", ".nbi", ".nbc")


def _owning_package(path: Path, packages: dict[str, Path]) -> str:
    """The package whose folder is the nearest ancestor of ``path`` with an ``__init__.py``."""
    folder = path.parent
    while not (folder / "__init__.py").exists():
        folder = folder.parent
    (name,) = (n for n, f in packages.items() if f == folder)
    return name


# --------------------------------------------------------------------------- fast: pyproject
def test_one_top_level_package_is_mapped() -> None:
    assert all(p == TOP_LEVEL or p.startswith(TOP_LEVEL + ".") for p in PACKAGE_DIR)
    assert all(p == TOP_LEVEL or p.startswith(TOP_LEVEL + ".") for p in SETUPTOOLS["packages"])
    assert PACKAGE_DIR[f"{TOP_LEVEL}.drivers"] == "drivers"


def test_packages_list_is_the_folders_with_an_init() -> None:
    listed = SETUPTOOLS["packages"]
    assert len(listed) == len(set(listed)), "a package is listed twice"
    assert sorted(listed) == sorted(tree_packages())


def test_no_module_outside_a_package() -> None:
    """A folder with modules but no ``__init__.py`` would be left out of the wheel."""
    orphans = [py.relative_to(ROOT).as_posix()
               for folder in PACKAGE_DIR.values() for py in (ROOT / folder).rglob("*.py")
               if not (py.parent / "__init__.py").exists()]
    assert not orphans


def test_package_data_globs_match_files() -> None:
    for package, patterns in SETUPTOOLS["package-data"].items():
        assert package in SETUPTOOLS["packages"], package
        for pattern in patterns:
            matches = [p for p in package_folder(package).glob(pattern) if p.is_file()]
            assert matches, f"package-data {package}: {pattern!r} matches no file"


def test_every_data_file_is_package_data() -> None:
    """Every file in a package that is not Python source is in its ``package-data``."""
    data, packages = SETUPTOOLS["package-data"], tree_packages()
    left_out = []
    for folder in {ROOT / f for f in PACKAGE_DIR.values()}:
        for path in folder.rglob("*"):
            if not path.is_file() or path.suffix == ".py" or _is_source_junk(path):
                continue
            package = _owning_package(path, packages)
            rel = path.relative_to(packages[package]).as_posix()
            if not any(fnmatch.fnmatch(rel, g) for g in data.get(package, [])):
                left_out.append(path.relative_to(ROOT).as_posix())
    assert not left_out, f"data files the wheel would leave out: {left_out}"


@pytest.mark.parametrize(("group", "name", "target"), [
    (group, name, target) for group, items in ENTRY_POINTS.items()
    for name, target in items.items()])
def test_entry_points_name_code_in_the_tree(group: str, name: str, target: str) -> None:
    module, _, attr = target.partition(":")
    if not module.startswith(TOP_LEVEL + ".") and module != TOP_LEVEL:
        pytest.fail(f"[{group}] {name} = {target!r} is outside {TOP_LEVEL}")
    package, _, leaf = module.rpartition(".")
    path = package_folder(package) / f"{leaf}.py"
    if not path.exists():
        path = package_folder(module) / "__init__.py"
    assert path.exists(), f"[{group}] {name}: no module {module}"
    tree = ast.parse(path.read_text(encoding="utf-8"))
    defined = {n.name for n in tree.body if isinstance(n, ast.FunctionDef | ast.ClassDef)}
    defined |= {t.id for n in tree.body if isinstance(n, ast.Assign)
                for t in n.targets if isinstance(t, ast.Name)}
    assert attr in defined, f"[{group}] {name}: {module} defines no {attr}"


# --------------------------------------------------------------------------- slow: the wheel
@pytest.fixture(scope="module")
def workdir() -> Iterator[Path]:
    """One temporary folder, outside the repository, for the wheel, the venv and the runs."""
    path = Path(tempfile.mkdtemp(prefix="nsbc-rt-packaging-"))
    assert ROOT not in path.parents
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _run(args: list[str], timeout: float, **kwargs) -> subprocess.CompletedProcess:
    proc = subprocess.run(args, capture_output=True, text=True, timeout=timeout, **kwargs)
    assert proc.returncode == 0, (f"{' '.join(map(str, args))} exited {proc.returncode}\n"
                                  f"stdout:\n{proc.stdout[-4000:]}\nstderr:\n{proc.stderr[-4000:]}")
    return proc


@pytest.fixture(scope="module")
def wheel(workdir: Path) -> Path:
    """The wheel, built from a copy of the sources (no ``build/`` left in the repository)."""
    src = workdir / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    for folder in set(PACKAGE_DIR.values()):
        shutil.copytree(ROOT / folder, src / folder,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc"))
    started = time.monotonic()
    _run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-w",
          str(workdir / "dist"), "-q"], timeout=300, cwd=workdir)
    print(f"\nwheel built in {time.monotonic() - started:.1f} s")
    (built,) = (workdir / "dist").glob("*.whl")
    return built


def _wheel_names(wheel: Path) -> list[str]:
    with zipfile.ZipFile(wheel) as zf:
        return zf.namelist()


def _dist_info(wheel: Path) -> str:
    (info,) = {n.split("/")[0] for n in _wheel_names(wheel) if n.split("/")[0].endswith(
        ".dist-info")}
    return info


@pytest.mark.slow
def test_wheel_has_exactly_one_top_level_package(wheel: Path) -> None:
    names = _wheel_names(wheel)
    tops = {n.split("/")[0] for n in names}
    assert tops == {TOP_LEVEL, _dist_info(wheel)}
    assert not any(n.startswith("drivers/") for n in names)
    with zipfile.ZipFile(wheel) as zf:
        assert zf.read(f"{_dist_info(wheel)}/top_level.txt").decode().split() == [TOP_LEVEL]


@pytest.mark.slow
def test_wheel_holds_every_module_and_nothing_else(wheel: Path) -> None:
    in_wheel = {n for n in _wheel_names(wheel) if n.endswith(".py")}
    in_tree = set()
    for package, folder in tree_packages().items():
        for py in folder.glob("*.py"):
            in_tree.add("/".join([*package.split("."), py.name]))
    assert in_wheel == in_tree


@pytest.mark.slow
def test_wheel_holds_the_license(wheel: Path) -> None:
    """LICENSE (MIT) is in the dist-info and the metadata names it."""
    info = _dist_info(wheel)
    (license_name,) = [n for n in _wheel_names(wheel) if n.startswith(f"{info}/")
                       and n.rsplit("/", 1)[-1] == "LICENSE"]
    with zipfile.ZipFile(wheel) as zf:
        assert zf.read(license_name) == (ROOT / "LICENSE").read_bytes()
        metadata = zf.read(f"{info}/METADATA").decode()
    assert "License-File: LICENSE" in metadata.splitlines()
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")


@pytest.mark.slow
def test_wheel_holds_the_dbc_and_the_schemas(wheel: Path) -> None:
    names = set(_wheel_names(wheel))
    assert DBC in names
    schemas = {f"{SCHEMAS}/{p.name}" for p in (ROOT / "nsbc_rt/service/schemas").iterdir()
               if p.is_file()}
    assert schemas and schemas <= names


@pytest.mark.slow
def test_wheel_metadata_lists_the_entry_points(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as zf:
        text = zf.read(f"{_dist_info(wheel)}/entry_points.txt").decode()
    parser = configparser.ConfigParser(delimiters=("=",))
    parser.optionxform = str  # entry point names are case-sensitive
    parser.read_string(text)
    found = {group: dict(parser[group]) for group in parser.sections()}
    assert found == ENTRY_POINTS
    assert set(found["nsbc_rt.drivers"]) >= {"sim", "can"}
    assert set(found["nsbc_rt.driver_settings"]) >= {"sim", "can"}
    assert found["can.interface"]["nsbc_ipc"] == "nsbc_rt.drivers.canbus.bus:IpcBus"
    assert found["console_scripts"]["nsbc-rt"] == "nsbc_rt.cli:main"


# --------------------------------------------------------------------------- slow: installed
def _constraints(path: Path) -> Path:
    """The versions installed here (``pip freeze``), as a constraints file for the venv."""
    frozen = _run([sys.executable, "-m", "pip", "freeze", "--exclude-editable"],
                  timeout=120).stdout.splitlines()
    lines = [line for line in frozen if line and not line.startswith(("-e", "#"))
             and " @ " not in line and not line.lower().startswith(("nsbc-rt", "nsbc_rt"))]
    path.write_text("\n".join(lines) + "\n")
    return path


def _clean_env(venv_dir: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")}
    env["PATH"] = f"{venv_dir / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["VIRTUAL_ENV"] = str(venv_dir)
    env["PYTHONNOUSERSITE"] = "1"
    return env


@pytest.fixture(scope="module")
def installed(workdir: Path, wheel: Path) -> tuple[Path, dict[str, str], Path]:
    """(venv, environment, a working folder outside the repository) with the wheel installed."""
    venv_dir = workdir / "venv"
    started = time.monotonic()
    venv.EnvBuilder(with_pip=True, clear=True).create(venv_dir)
    env = _clean_env(venv_dir)
    _run([str(venv_dir / "bin" / "python"), "-m", "pip", "install", "-q",
          "--only-binary=:all:", "-c", str(_constraints(workdir / "constraints.txt")),
          str(wheel)], timeout=900, env=env, cwd=workdir)
    print(f"\nfresh venv with the wheel and its dependencies in "
          f"{time.monotonic() - started:.1f} s")
    cwd = workdir / "elsewhere"
    cwd.mkdir()
    return venv_dir, env, cwd


@pytest.mark.slow
def test_installed_console_script_prints_the_version(installed) -> None:
    venv_dir, env, cwd = installed
    out = _run([str(venv_dir / "bin" / "nsbc-rt"), "--version"], timeout=120, env=env,
               cwd=cwd).stdout
    assert out.strip() == f"nsbc-rt {PYPROJECT['project']['version']}"


@pytest.mark.slow
def test_installed_module_cli_help(installed) -> None:
    venv_dir, env, cwd = installed
    out = _run([str(venv_dir / "bin" / "python"), "-m", "nsbc_rt.cli", "--help"], timeout=120,
               env=env, cwd=cwd).stdout
    assert "simulate" in out and "daemon" in out


@pytest.mark.slow
def test_installed_package_data_and_entry_points(installed) -> None:
    venv_dir, env, cwd = installed
    script = textwrap.dedent(f"""
        import importlib.resources, json, sys
        from importlib import metadata
        from pathlib import Path

        import can
        import can.interfaces

        import nsbc_rt
        from nsbc_rt.drivers.can import protocol
        from nsbc_rt.hardware.driver import Driver
        from nsbc_rt.hardware.registry import ENTRY_POINT_GROUP, SETTINGS_GROUP
        from nsbc_rt.service.mcap_part import sample_block_msgdef
        from nsbc_rt.service.mcap_read import SCHEMA_DIR

        venv, repo = Path(sys.prefix).resolve(), Path({str(ROOT)!r})
        assert Path(nsbc_rt.__file__).resolve().is_relative_to(venv), nsbc_rt.__file__
        assert not any(Path(p or ".").resolve() == repo for p in sys.path), sys.path

        # one nsbc-rt distribution on the path: the wheel's, in the venv
        dists = [d for d in metadata.distributions() if d.metadata["Name"] == "nsbc-rt"]
        assert len(dists) == 1, [str(d.locate_file("")) for d in dists]
        assert Path(dists[0].locate_file("")).resolve().is_relative_to(venv)

        loaded = {{}}
        for group, expected in {ENTRY_POINTS!r}.items():
            eps = [ep for ep in metadata.entry_points(group=group) if ep.name in expected]
            loaded[group] = {{ep.name: ep.value for ep in eps}}
            for ep in eps:
                obj = ep.load()
                if group == ENTRY_POINT_GROUP:
                    assert issubclass(obj, Driver), ep
                elif group == "can.interface":
                    assert issubclass(obj, can.BusABC), ep
                else:
                    assert callable(obj), ep
        assert SETTINGS_GROUP in loaded
        assert "nsbc_ipc" in can.interfaces.VALID_INTERFACES

        proto = protocol.load_protocol()
        assert Path(proto.path).resolve().is_relative_to(venv), proto.path
        assert Path(proto.path).name == "nsbc_table.dbc" and proto.packers

        schemas = importlib.resources.files("nsbc_rt.service") / "schemas"
        names = sorted(p.name for p in schemas.iterdir())
        for p in schemas.iterdir():
            if p.name.endswith(".json"):
                json.loads(p.read_text())
        assert SCHEMA_DIR.resolve().is_relative_to(venv), SCHEMA_DIR
        assert "float64[]" in sample_block_msgdef()
        print(json.dumps({{"entry_points": loaded, "schemas": names}}))
    """)
    out = _run([str(venv_dir / "bin" / "python"), "-c", script], timeout=300, env=env,
               cwd=cwd).stdout
    report = json.loads(out.strip().splitlines()[-1])
    assert report["entry_points"] == ENTRY_POINTS
    assert report["schemas"] == sorted(p.name for p in (ROOT / SCHEMAS).iterdir()
                                       if p.is_file())


@pytest.mark.slow
def test_installed_simulate_prints_one_json_line(installed) -> None:
    venv_dir, env, cwd = installed
    proc = _run([str(venv_dir / "bin" / "nsbc-rt"), "simulate", "--config",
                 str(ROOT / "configs" / "paper-sim.toml"), "--scale", "0.1",
                 "--case", "nsbc:LM1", "--json"], timeout=600, env=env, cwd=cwd)
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1, proc.stdout
    run = json.loads(lines[0])
    assert (run["controller"], run["model"], run["scale"]) == ("nsbc", "LM1", 0.1)
    assert run["record"] == "synthetic"
    assert 0.0 < run["S_t"] <= 100.0 and 0.0 < run["S_f"] <= 100.0
    assert sorted(p.name for p in cwd.iterdir()) == []  # it wrote nothing where it ran
