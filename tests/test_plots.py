"""The paper-style PNGs: files are written, are PNGs, and are named as documented."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
import pytest

from nsbc_rt.config import MetricsConfig, load_config
from nsbc_rt.control.models import LinearModel
from nsbc_rt.control.stability import analyse, analyse_config, bare_table_plant
from nsbc_rt.plots import plot_run, plot_stability, run_stem
from nsbc_rt.simulate import RunResult

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "paper-sim.toml"
BAND_HZ = MetricsConfig().band_hz


def _is_png(path: Path) -> bool:
    data = path.read_bytes()
    return len(data) > 1000 and data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"


def _synthetic_run(n: int = 400, storeys: int = 1, controller: str = "nsbc",
                   model: str = "LM1", scale: float = 0.8) -> RunResult:
    """A small made-up run: a 2 Hz burst, a slipping interface, a hysteretic storey."""
    fs = 100.0
    t = np.arange(n) / fs
    ref = 3.0 * np.sin(2 * np.pi * 2.0 * t) * np.exp(-((t - 2.0) / 1.0) ** 2)
    rng = np.random.default_rng(0)
    table = ref + 0.05 * rng.standard_normal(n)
    sliding_vel = 0.2 * np.cos(2 * np.pi * 1.0 * t)
    sliding_disp = np.cumsum(sliding_vel) / fs
    mu = np.where(np.abs(sliding_vel) > 1e-3, 0.15 + 0.07 * np.exp(-20 * np.abs(sliding_vel)),
                  0.1) * np.sign(sliding_vel)
    drift = np.stack([0.01 * (i + 1) * np.sin(2 * np.pi * 1.5 * t) for i in range(storeys)],
                     axis=1)
    shear = 43000.0 * drift + 500.0 * np.cos(2 * np.pi * 1.5 * t)[:, None]
    parts = {name: np.zeros(n) for name in ("drive", "u_r", "u_sigma", "u_e", "model_accel",
                                            "sigma")}
    plant = {"table_accel_true": ref, "table_accel": table, "table_disp_true": np.zeros(n),
             "table_disp": np.zeros(n), "sliding_disp": sliding_disp,
             "sliding_vel": sliding_vel, "friction_coeff": mu,
             "slipping": np.abs(sliding_vel) > 1e-3, "storey_drift": drift,
             "storey_shear": shear}
    return RunResult(controller=controller, model=model, scale=scale, sample_rate_hz=fs,
                     time_s=t, reference_accel=ref, table_accel=table, parts=parts,
                     plant=plant, S_t=95.73, S_f=99.13)


def test_backend_is_agg():
    assert matplotlib.get_backend().lower() == "agg"


def test_plot_run_writes_named_png(tmp_path):
    paths = plot_run(_synthetic_run(), tmp_path / "figs", band_hz=BAND_HZ)
    assert [p.name for p in paths] == ["nsbc_LM1_0.80.png"]
    assert all(_is_png(p) for p in paths)


@pytest.mark.parametrize("storeys", [0, 3])
def test_plot_run_any_number_of_storeys(tmp_path, storeys):
    result = _synthetic_run(storeys=max(storeys, 1), controller="ibc", model="LM1.5",
                            scale=0.2)
    if storeys == 0:
        del result.plant["storey_drift"], result.plant["storey_shear"]
    paths = plot_run(result, tmp_path, stem="custom", band_hz=BAND_HZ)
    assert [p.name for p in paths] == ["custom.png"]
    assert _is_png(paths[0])


def test_run_stem_is_file_safe():
    assert run_stem(_synthetic_run(model="LM1.5", scale=1.0)) == "nsbc_LM1.5_1.00"
    assert run_stem(_synthetic_run(model="my model/2")) == "nsbc_my-model-2_0.80"


def test_plot_stability_writes_png(tmp_path):
    config = load_config(CONFIG)
    results = analyse_config(config, ["LM1", "LM1.5"])
    path = plot_stability(results, tmp_path / "sub" / "stability.png")
    assert path == tmp_path / "sub" / "stability.png"
    assert _is_png(path)


def test_plot_stability_with_exact_zero_error(tmp_path):
    """A perfect model with no delay: OL = 0 and G_e/r = 0 (nothing to draw on log axes)."""
    table = bare_table_plant(load_config(CONFIG).system)
    plant = LinearModel(table.name, table.num, table.den, 0.0)
    result = analyse(plant, plant=plant, freq_hz=np.geomspace(1e-3, 1e3, 2001))
    assert np.all(result.open_loop == 0) and np.all(result.error_tf == 0)
    path = plot_stability([result], tmp_path / "zero.png")
    assert _is_png(path)
