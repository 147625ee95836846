"""``[driver.can]`` interface/channel from python-can's own configuration when absent.

Each test runs with ``HOME`` a temporary folder (so ``~/.canrc``, ``~/.can`` and
``~/can.conf`` are the test's), python-can's environment variables removed or set by
the test, and ``can.rc`` left as it was; monkeypatch restores all of it.
"""

from __future__ import annotations

import os
from pathlib import Path

import can
import pytest

from nsbc_rt.config import load_config
from nsbc_rt.drivers.can.backend import open_bus
from nsbc_rt.drivers.can.settings import CanSettings
from nsbc_rt.errors import ConfigError, DriverError

REPO_ROOT = Path(__file__).resolve().parents[1]
HIL = REPO_ROOT / "configs" / "hil-can.toml"
ENV = ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")
CONTEXT = "HIL"


@pytest.fixture
def home(tmp_path, monkeypatch) -> Path:
    """A temporary HOME without python-can configuration, python-can's variables unset."""
    if os.path.exists("/etc/can.conf"):
        pytest.skip("/etc/can.conf exists on this machine: python-can reads it first")
    folder = tmp_path / "home"
    folder.mkdir()
    monkeypatch.setenv("HOME", str(folder))
    for name in ENV:
        monkeypatch.delenv(name, raising=False)
        monkeypatch.delenv(f"{name}_{CONTEXT}", raising=False)
    for key in ("interface", "bustype", "channel"):
        assert key not in can.rc, f"can.rc[{key!r}] is set in this process"
    return folder


def config_with(tmp_path: Path, lines: dict[str, str | None]) -> Path:
    """hil-can.toml with the ``[driver.can]`` keys of ``lines`` replaced (None: removed)."""
    text = HIL.read_text()
    out = []
    for line in text.splitlines():
        key = line.split("=", 1)[0].strip()
        if key in lines and "=" in line and line.index("=") < 40:
            if lines[key] is not None:
                out.append(f"{key} = {lines[key]}")
            continue
        out.append(line)
    text = "\n".join(out) + "\n"
    for key, value in lines.items():
        if value is not None and f"{key} = {value}" not in text:
            text = text.replace("[driver.can]", f"[driver.can]\n{key} = {value}", 1)
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def can_settings(path: Path) -> CanSettings:
    return load_config(path).driver.settings_of("can")


NO_BUS_KEYS = {"interface": None, "channel": None}


def test_canrc_supplies_interface_and_channel(home, tmp_path) -> None:
    (home / ".canrc").write_text("[default]\ninterface = virtual\nchannel = rc-chan\n"
                                 "bitrate = 500000\n")
    settings = can_settings(config_with(tmp_path, NO_BUS_KEYS))
    assert (settings.interface, settings.channel) == ("virtual", "rc-chan")
    assert settings.from_python_can == ("interface", "channel")
    assert settings.bitrate == 1_000_000  # ours: python-can's configuration gives only the bus
    assert "from python-can's configuration" in settings.bus_description()
    bus = open_bus(settings)  # the bus opens where python-can's configuration says
    try:
        assert bus.channel_info == "Virtual bus channel rc-chan"
    finally:
        bus.shutdown()


def test_our_toml_wins_over_canrc_and_environment(home, tmp_path, monkeypatch) -> None:
    (home / ".canrc").write_text("[default]\ninterface = virtual\nchannel = rc-chan\n")
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "env-chan")
    settings = can_settings(HIL)
    assert (settings.interface, settings.channel) == ("nsbc_ipc", "/tmp/nsbc-can0")
    assert settings.from_python_can == ()
    assert settings.bus_description() == "interface 'nsbc_ipc', channel '/tmp/nsbc-can0'"
    # one key given: it wins, the other comes from python-can's configuration
    settings = can_settings(config_with(tmp_path, {"interface": '"virtual"', "channel": None}))
    assert (settings.interface, settings.channel) == ("virtual", "env-chan")
    assert settings.from_python_can == ("channel",)


def test_environment_before_files_and_channel_types(home, tmp_path, monkeypatch) -> None:
    (home / ".can").write_text("[default]\ninterface = virtual\nchannel = 3\n")
    settings = can_settings(config_with(tmp_path, NO_BUS_KEYS))
    assert settings.channel == 3  # python-can's own cast, as can.Bus() would get it
    monkeypatch.setenv("CAN_CHANNEL", "env-chan")  # python-can: environment before files
    settings = can_settings(config_with(tmp_path, NO_BUS_KEYS))
    assert (settings.interface, settings.channel) == ("virtual", "env-chan")
    monkeypatch.setitem(can.rc, "channel", "rc-dict")  # can.rc before everything
    settings = can_settings(config_with(tmp_path, NO_BUS_KEYS))
    assert settings.channel == "rc-dict"


def test_nothing_configured_keeps_the_defaults(home, tmp_path, monkeypatch) -> None:
    path = config_with(tmp_path, NO_BUS_KEYS)
    settings = can_settings(path)
    assert (settings.interface, settings.channel) == ("nsbc_ipc", "/tmp/nsbc-can0")
    assert settings.from_python_can == ()
    # a channel alone names no interface: python-can's configuration is not used
    monkeypatch.setenv("CAN_CHANNEL", "env-chan")
    settings = can_settings(path)
    assert (settings.interface, settings.channel) == ("nsbc_ipc", "/tmp/nsbc-can0")


def test_config_context_selects_the_section(home, tmp_path) -> None:
    (home / ".canrc").write_text("[default]\ninterface = virtual\nchannel = plain\n"
                                 f"[{CONTEXT}]\nchannel = hil-chan\n")
    path = config_with(tmp_path, {**NO_BUS_KEYS, "config_context": f'"{CONTEXT}"'})
    settings = can_settings(path)
    assert (settings.interface, settings.channel) == ("virtual", "hil-chan")
    assert settings.config_context == CONTEXT
    assert settings.bus_kwargs()["config_context"] == CONTEXT
    bus = open_bus(settings)
    try:
        assert bus.channel_info == "Virtual bus channel hil-chan"
    finally:
        bus.shutdown()


@pytest.mark.parametrize("canrc,env,lines,key,what", [
    ("[default]\ninterface = no_such_bus\nchannel = x\n", {}, NO_BUS_KEYS,
     "driver.can.interface", "is not set, and python-can's configuration names no python-can "
                             "interface"),
    ("", {}, {"interface": '"no_such_bus"', "channel": None},
     "driver.can.interface", "names no python-can interface: 'no_such_bus' (known: "),
    ("", {"CAN_CONFIG": "{not json"}, NO_BUS_KEYS,
     "driver.can.interface", "python-can's configuration cannot be read"),
    ("[default\ninterface = virtual\n", {}, NO_BUS_KEYS,
     "driver.can.interface", "python-can's configuration cannot be read"),
])
def test_bad_python_can_configuration_names_key_and_file(home, tmp_path, monkeypatch, canrc,
                                                         env, lines, key, what) -> None:
    if canrc:
        (home / ".canrc").write_text(canrc)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    path = config_with(tmp_path, lines)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert key in message and str(path) in message and what in message, message
    assert "\n" not in message


def test_an_unopenable_bus_says_where_its_settings_came_from(home) -> None:
    settings = CanSettings(interface="socketcan", channel="nsbc-no-such-can9",
                           from_python_can=("channel",))
    with pytest.raises(DriverError, match=r"interface 'socketcan', channel 'nsbc-no-such-can9' "
                                          r"\(channel from python-can's configuration\)"):
        open_bus(settings)
