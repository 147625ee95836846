"""The config loader: unknown keys and impossible values name the key and the file."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nsbc_rt.config import SupervisorLimits, load_config, parse_config
from nsbc_rt.drivers.can.settings import CanSettings
from nsbc_rt.drivers.sim.settings import PlantConfig, StoreySpring
from nsbc_rt.errors import ConfigError, NsbcError
from nsbc_rt.hardware import registry

PAPER = Path("configs/paper-sim.toml")


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


def _replace(old: str, new: str) -> str:
    text = PAPER.read_text()
    assert old in text, old
    return text.replace(old, new, 1)


def test_paper_config_loads_with_its_section_3_values():
    config = load_config(PAPER)
    system = config.system
    assert (system.table_mass_kg, system.table_damping_Ns_per_m,
            system.table_stiffness_N_per_m) == (315.0, 4780.0, 71060.0)
    assert system.sliding_mass_kg == 225.0 and system.delay_s == 0.004
    (storey,) = system.storeys
    assert (storey.mass_kg, storey.damping_Ns_per_m, storey.stiffness_N_per_m) == (
        200.0, 120.0, 43000.0)
    friction = config.plant.friction
    assert (friction.mu_max, friction.mu_min, friction.gamma_s_per_m, friction.eps_v_mps) == (
        0.22, 0.15, 20.0, 0.001)
    assert config.plant.springs[0].elastic_limits_m == (0.03, 0.15)
    assert config.models["LM1.5"].damping_scale == 1.5
    assert config.models["LM1.5"].stiffness_scale == 1.5
    assert [(c.controller, c.model) for c in config.cases] == [
        ("ibc", "LM1"), ("nsbc", "LM1"), ("nsbc", "LM1.5")]
    with pytest.raises(AttributeError):
        config.system.table_mass_kg = 1.0  # frozen


@pytest.mark.parametrize("old,new,key,what", [
    ("sliding_mass_kg = 225.0", "sliding_mass_kg = 225.0\nsliding_mas_kg = 3",
     "system.sliding_mas_kg", "not a known key"),
    ("table_mass_kg = 315.0", "table_mass_kg = -315.0", "system.table_mass_kg", "> 0"),
    ("filter_band_hz = [0.2, 20.0]", "filter_band_hz = [0.2, 600.0]",
     "controller.filter_band_hz", "Nyquist"),
    ("delay_s = 0.004               # tau", "delay_s = -0.004", "system.delay_s", "> 0"),
    ("mu_min = 0.15\n", "mu_min = 0.3\n", "plant.friction.mu_min", "mu_max"),
    ("mass_kg = 200.0               # m2", "mass_kg = \"heavy\"",
     "system.storey[0].mass_kg", "number"),
    ("model = \"LM1.5\"", "model = \"LM2\"", "simulate.case[2].model", "no model"),
    ("sample_rate_hz = 1000.0", "sample_rate_hz = 10.0", "loop.sample_rate_hz", "between"),
    ("substep_s = 5.0e-5", "substep_s = 0.01", "plant.substep_s", "sample period"),
])
def test_bad_values_name_key_and_file(tmp_path, old, new, key, what):
    path = _write(tmp_path, _replace(old, new))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert str(path) in message
    assert f"[{key}]" in message
    assert re.search(re.escape(what), message), message
    assert isinstance(info.value, ValueError) and isinstance(info.value, NsbcError)


def test_unknown_top_level_section(tmp_path):
    path = _write(tmp_path, PAPER.read_text() + "\n[plnat]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"\[plnat\] is not a known key"):
        load_config(path)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(_write(tmp_path, "[loop\nsample_rate_hz = 1"))


# --------------------------------------------------------------------------- [driver], [plant]
HIL = Path("configs/hil-can.toml")
#: the keys [driver.can] knows (CanSettings' fields)
CAN_KEYS = frozenset(f.name for f in dataclasses.fields(CanSettings))
#: the keys [plant] knows (PlantConfig's fields, the springs as [[plant.storey]])
PLANT_KEYS = frozenset(f.name for f in dataclasses.fields(PlantConfig)) - {"springs"} | {
    "storey"}


def _key_and_file(info: pytest.ExceptionInfo, key: str, path: Path) -> None:
    assert info.value.key == key and info.value.file == str(path)
    assert f"[{key}]" in str(info.value) and str(path) in str(info.value)


def _raised_in(info: pytest.ExceptionInfo, module_file: str) -> bool:
    """True if ``module_file`` is on the error's traceback (the backend raised it)."""
    return any(Path(str(entry.path)).as_posix().endswith(module_file)
               for entry in info.traceback)


def test_the_core_knows_only_driver_backend_and_defaults_to_sim():
    paper = load_config(PAPER)
    assert paper.driver.backend == "sim" and set(paper.driver.settings) == {"sim"}
    assert paper.driver.settings_of("sim") is paper.plant
    assert paper.driver.settings_of("can") is None
    assert isinstance(paper.safety, SupervisorLimits)
    hil = load_config(HIL)
    assert hil.driver.backend == "can"
    can = hil.driver.settings_of("can")
    assert isinstance(can, CanSettings) and can.bridge_samples == 3 and can.heartbeat_s == 0.1
    with pytest.raises(TypeError):
        hil.driver.settings["can"] = None  # read-only


def test_the_selected_backend_gets_its_defaults_without_a_table(tmp_path):
    text = HIL.read_text()
    start = text.index("[driver.can]")
    end = text.index("[daemon]")
    path = _write(tmp_path, text[:start] + text[end:])
    config = load_config(path)
    assert config.driver.backend == "can"
    settings = config.driver.settings_of("can")
    assert settings == dataclasses.replace(CanSettings(), gateway_drive_wait_s=0.0005)


def test_every_driver_table_is_validated_not_only_the_selected_backends(tmp_path):
    path = _write(tmp_path, PAPER.read_text() + "\n[driver.can]\nbitrat = 500000\n")
    with pytest.raises(ConfigError, match="not a known key") as info:
        load_config(path)
    _key_and_file(info, "driver.can.bitrat", path)
    assert _raised_in(info, "drivers/can/settings.py")        # by the can backend's parser
    config = load_config(_write(tmp_path, PAPER.read_text() + "\n[driver.can]\nbitrate = "
                                          "500000\n"))
    assert config.driver.backend == "sim" and config.driver.settings_of("can").bitrate == 500000


@pytest.mark.parametrize("old,new,key,what", [
    ("bitrate = 1000000", "bitrate = 1000000\nbitrat = 1", "driver.can.bitrat", "known key"),
    ("bitrate = 1000000", "bitrate = 100", "driver.can.bitrate", ">= 10000"),
    ('bridge = "hold"', 'bridge = "guess"', "driver.can.bridge", "hold, extrapolate"),
    ("heartbeat_s = 0.1", "heartbeat_s = 0.0001", "driver.can.heartbeat_s", "sample period"),
    ('channel = "/tmp/nsbc-can0"', 'channel = ""', "driver.can.channel", "empty"),
    ('\nbackend = "can"', '\nbackend = "cann"', "driver.backend", "known backends: can, sim"),
])
def test_bad_driver_tables_name_key_and_file(tmp_path, old, new, key, what):
    text = HIL.read_text()
    assert old in text, old
    path = _write(tmp_path, text.replace(old, new, 1))
    with pytest.raises(ConfigError, match=re.escape(what)) as info:
        load_config(path)
    _key_and_file(info, key, path)
    if key.startswith("driver.can."):
        assert _raised_in(info, "drivers/can/settings.py")


def test_driver_sim_is_refused_the_sim_backends_table_is_plant(tmp_path):
    path = _write(tmp_path, PAPER.read_text() + "\n[driver.sim]\nstroke_m = 0.4\n")
    with pytest.raises(ConfigError, match=r"sim backend's table is \[plant\]") as info:
        load_config(path)
    _key_and_file(info, "driver.sim", path)


def test_unknown_driver_keys_and_tables_are_refused(tmp_path):
    path = _write(tmp_path, PAPER.read_text() + '\n[driver]\nbakend = "can"\n')
    with pytest.raises(ConfigError, match="not a known key") as info:
        load_config(path)
    _key_and_file(info, "driver.bakend", path)
    path = _write(tmp_path, PAPER.read_text() + "\n[driver.cann]\nbitrate = 1\n")
    with pytest.raises(ConfigError, match="unknown driver backend 'cann'") as info:
        load_config(path)
    _key_and_file(info, "driver.cann", path)
    path = _write(tmp_path, PAPER.read_text() + '\n[driver]\nbackend = "nope"\n')
    with pytest.raises(ConfigError, match="names no driver backend") as info:
        load_config(path)
    _key_and_file(info, "driver.backend", path)


def test_plant_backend_is_an_unknown_key(tmp_path):
    path = _write(tmp_path, _replace("[plant]\n", '[plant]\nbackend = "sim"\n'))
    with pytest.raises(ConfigError, match=r"not a known key.*always the sim backend") as info:
        load_config(path)
    _key_and_file(info, "plant.backend", path)
    assert _raised_in(info, "drivers/sim/settings.py")        # by the sim backend's parser


def test_plant_defaults_without_a_plant_table(tmp_path):
    text = PAPER.read_text()
    start = text.index("[plant]")
    end = text.index("[reference]")
    config = load_config(_write(tmp_path, text[:start] + text[end:]))
    assert config.plant == dataclasses.replace(PlantConfig(), springs=(StoreySpring(),))


def test_a_registered_backend_validates_its_own_table(tmp_path, monkeypatch):
    seen = []

    def parse(table, context):
        seen.append((dict(table), context.key, context.file, context.sample_rate_hz))
        if "gain" not in table:
            raise ConfigError("is required", file=context.file, key=f"{context.key}.gain")
        return {"gain": table["gain"]}

    monkeypatch.setattr(registry, "_registered", {})
    monkeypatch.setattr(registry, "_registered_settings", {})
    registry.register_backend("rig", "nsbc_rt.drivers.sim.backend:SimPlantDriver", parse)
    path = _write(tmp_path, PAPER.read_text() + '\n[driver]\nbackend = "rig"\n'
                                                 "[driver.rig]\ngain = 2.5\n")
    config = load_config(path)
    assert config.driver.backend == "rig" and config.driver.settings_of("rig") == {"gain": 2.5}
    assert seen == [({"gain": 2.5}, "driver.rig", str(path), 1000.0)]
    path = _write(tmp_path, PAPER.read_text() + '\n[driver]\nbackend = "rig"\n')
    with pytest.raises(ConfigError, match="is required") as info:   # its table, empty
        load_config(path)
    _key_and_file(info, "driver.rig.gain", path)


def test_a_backend_without_options_refuses_a_non_empty_table(tmp_path, monkeypatch):
    monkeypatch.setattr(registry, "_registered", {})
    monkeypatch.setattr(registry, "_registered_settings", {})
    registry.register_backend("bare", "nsbc_rt.drivers.sim.backend:SimPlantDriver")
    monkeypatch.setattr(registry, "_lookup", _no_builtin_settings(registry._lookup, "bare"))
    path = _write(tmp_path, PAPER.read_text() + "\n[driver.bare]\nx = 1\n")
    with pytest.raises(ConfigError, match="has no options") as info:
        load_config(path)
    _key_and_file(info, "driver.bare.x", path)


def _no_builtin_settings(lookup, name):
    """``registry._lookup`` that finds no settings parser for ``name`` (only its class)."""
    def patched(backend, registered, group, builtin):
        if backend == name and group == registry.SETTINGS_GROUP:
            return None
        return lookup(backend, registered, group, builtin)
    return patched


_identifiers = st.from_regex(r"[a-z][a-z0-9_]{0,15}", fullmatch=True)


@settings(max_examples=60, deadline=None)
@given(key=_identifiers.filter(lambda k: k not in CAN_KEYS))
def test_any_unknown_can_key_is_named_by_the_can_backend(key):
    with pytest.raises(ConfigError, match="not a known key") as info:
        parse_config({"system": SYSTEM, "driver": {"backend": "can", "can": {key: 1}}},
                     "rig.toml")
    assert info.value.key == f"driver.can.{key}" and info.value.file == "rig.toml"


@settings(max_examples=60, deadline=None)
@given(key=_identifiers.filter(lambda k: k not in PLANT_KEYS))
def test_any_unknown_plant_key_is_named_by_the_sim_backend(key):
    with pytest.raises(ConfigError, match="not a known key") as info:
        parse_config({"system": SYSTEM, "plant": {key: 1}}, "rig.toml")
    assert info.value.key == f"plant.{key}" and info.value.file == "rig.toml"


@settings(max_examples=60, deadline=None)
@given(value=st.one_of(st.text(max_size=5), st.booleans(), st.floats(allow_nan=True),
                       st.integers(-10**6, 9_999), st.lists(st.integers(), max_size=2)))
def test_a_bad_bitrate_is_named(value):
    with pytest.raises(ConfigError) as info:
        parse_config({"system": SYSTEM, "driver": {"can": {"bitrate": value}}}, "rig.toml")
    assert info.value.key == "driver.can.bitrate"


#: a minimal [system]
SYSTEM = {"table_mass_kg": 315.0, "table_damping_Ns_per_m": 4780.0,
          "table_stiffness_N_per_m": 71060.0, "sliding_mass_kg": 225.0}
