import json
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from cds import sweep as sw
from cds.cli import cli
from cds.errors import CdsInputError
from cds.train import TrainOptions

BASE = 'cohort = "synth_200"\nsteps = 20\neval_repeats = 1\nreports = false\n'
GRID = '[grid]\n"network.n_heads" = [2, 3]\n'


def _write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _error(tmp_path, text, name="sweep.toml") -> tuple[str, Path]:
    p = _write(tmp_path, text, name)
    r = CliRunner().invoke(cli, ["sweep", str(p), "--out", str(tmp_path / "out")])
    assert r.exit_code == 2, r.output
    assert not (tmp_path / "out").exists()  # nothing was started
    return r.output.strip(), p


def test_unknown_key_names_the_key_and_the_valid_ones(tmp_path):
    out, p = _error(tmp_path, BASE + "learning_rate = 1e-4\n" + GRID)
    valid = ", ".join(sw.valid_keys() + ("grid",))
    assert out == "error: " + sw.ERR_UNKNOWN_KEY.format(path=p, key="learning_rate", valid=valid)
    assert "network.n_heads" in valid and "lr" in valid and "steps" in valid
    out, p = _error(tmp_path, BASE + '[grid]\n"network.nheads" = [2]\n')
    assert out == "error: " + sw.ERR_UNKNOWN_KEY.format(path=p, key="network.nheads", valid=valid)


def test_grid_errors_are_exact(tmp_path):
    out, p = _error(tmp_path, BASE + "[grid]\nlr = 3e-4\n")
    assert out == "error: " + sw.ERR_GRID_VALUES.format(path=p, key="lr")
    out, p = _error(tmp_path, BASE + "[grid]\nlr = []\n")
    assert out == "error: " + sw.ERR_GRID_VALUES.format(path=p, key="lr")
    out, p = _error(tmp_path, BASE + "[grid]\nsteps = [10, 20]\n")
    assert out == "error: " + sw.ERR_TWICE.format(path=p, key="steps")
    out, p = _error(tmp_path, json.dumps({"cohort": "synth_200", "grid": [1, 2]}), "sweep.json")
    assert out == "error: " + sw.ERR_GRID.format(path=p)
    out, p = _error(tmp_path, "cohort = [", "sweep.toml")
    assert out.startswith("error: sweep config " + str(p) + ": ")
    out, p = _error(tmp_path, BASE, "sweep.yaml")
    assert out == "error: " + sw.ERR_SUFFIX.format(path=p)


def test_bad_values_are_caught_before_any_trial_runs(tmp_path):
    out, p = _error(tmp_path, BASE + "[grid]\nlr = [3e-4, -1.0]\n")
    msg = "LearnerConfig.lr: invalid value -1.0; must be > 0"
    assert out == "error: " + sw.ERR_TRIAL.format(path=p, params=json.dumps({"lr": -1.0}), msg=msg)
    out, p = _error(tmp_path, BASE + '[grid]\n"network.n_heads" = [0]\n')
    assert out.endswith("NetworkConfig.n_heads: invalid value 0; must be an integer >= 1")
    out, p = _error(tmp_path, BASE + 'algo = "sac"\n' + GRID)
    assert "--algo 'sac' is not one of hybrid, ddqn, dqn" in out


def test_trials_are_the_cartesian_product_in_file_order(tmp_path):
    p = _write(tmp_path, BASE + '[grid]\n"network.n_heads" = [8, 12, 18]\nlr = [2e-5, 5e-5]\nseed = [1, 2]\n')
    cfg = sw.load_config(p)
    trials = cfg.trials()
    assert len(trials) == 12
    assert trials[0] == {"network.n_heads": 8, "lr": 2e-5, "seed": 1}
    assert trials[1] == {"network.n_heads": 8, "lr": 2e-5, "seed": 2}
    assert trials[-1] == {"network.n_heads": 18, "lr": 5e-5, "seed": 2}
    opts = cfg.options(trials[-1], tmp_path)
    lc = opts.learner_config()
    assert (lc.network.n_heads, lc.lr, lc.seed, lc.max_steps, opts.seed) == (18, 5e-5, 2, 20, 2)
    assert lc.network.d_k == 8 and lc.network.d_model == 32  # heads add width: W^O maps h d_k -> d


def test_learner_overrides_round_trip_and_validate():
    opts = TrainOptions(cohort="synth_200", learner_overrides={"lr": 5e-5, "network.n_heads": 12})
    again = TrainOptions.from_dict(json.loads(json.dumps(opts.to_dict())))
    assert again == opts and again.learner_config() == opts.learner_config()
    lc = opts.learner_config()
    assert lc.lr == 5e-5 and lc.network.n_heads == 12 and lc.network.d_k == 8
    assert TrainOptions().learner_config() == TrainOptions(learner_overrides={}).learner_config()
    with pytest.raises(CdsInputError) as exc:
        TrainOptions(learner_overrides={"network.heads": 3}).learner_config()
    assert str(exc.value).startswith("NetworkConfig: unknown key 'heads'; valid keys: encoder, d_model")
    with pytest.raises(CdsInputError) as exc:
        TrainOptions(learner_overrides={"lrate": 3}).learner_config()
    assert str(exc.value).startswith("LearnerConfig: unknown key 'lrate'; valid keys: algo, gamma, lr")


def test_missing_ray_is_one_line_naming_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    p = _write(tmp_path, BASE + GRID)
    r = CliRunner().invoke(cli, ["sweep", str(p), "--out", str(tmp_path / "out"), "--address", "local"])
    assert r.exit_code == 2
    assert r.output.strip() == "error: " + sw.ERR_NO_RAY
    assert "cds[sweep]" in sw.ERR_NO_RAY


def _check_results(results: dict, path: Path, grid_values):
    assert set(results) >= {"config", "trials"}
    assert results["config"]["grid"] == {"network.n_heads": grid_values}
    assert json.loads(path.read_text()) == results
    assert [t["params"] for t in results["trials"]] == [{"network.n_heads": v} for v in grid_values]
    for t in results["trials"]:
        assert set(t) == {"params", "metrics", "run"}
        m = t["metrics"]
        assert set(m) == {"tcr", "tcr_ci", "ss", "val_survival", "val_tcr", "fidelity", "latency_ms_p95"}
        assert 0 <= m["tcr_ci"][0] <= m["tcr"] <= m["tcr_ci"][1] <= 1
        assert 0 <= m["ss"] <= 1 and 0 <= m["fidelity"] <= 1 and m["latency_ms_p95"] > 0
        run = Path(t["run"])
        cfg = json.loads((run / "config.json").read_text())
        assert cfg["learner"]["network"]["n_heads"] == t["params"]["network.n_heads"]
        assert cfg["train"]["learner_overrides"] == t["params"]
        metrics = json.loads((run / "metrics.json").read_text())
        assert m["tcr"] == metrics["simulator"]["hybrid"]["tcr"]["value"]
        # the figure to select on comes from the validation patients, a different population
        assert m["val_tcr"] == metrics["validation"]["hybrid"]["tcr"]["value"]
        assert metrics["validation"]["hybrid"]["episodes"] == metrics["validation"]["patients"] * cfg["train"]["eval_repeats"]
        assert m["latency_ms_p95"] == metrics["explanation"]["latency_ms"]["p95"]


@pytest.mark.slow
def test_local_sweep_2x1(tmp_path):
    p = _write(tmp_path, BASE + GRID)
    r = CliRunner().invoke(cli, ["sweep", str(p), "--out", str(tmp_path / "out"), "--json"])
    assert r.exit_code == 0, r.output + str(r.exception)
    last = r.output.strip().splitlines()[-1]
    assert last.startswith("sweep: ")
    path = Path(last[len("sweep: "):])
    assert path.parent.name.startswith("sweep-") and path.parent.parent == (tmp_path / "out").resolve()
    results = json.loads(path.read_text())
    _check_results(results, path, [2, 3])
    table = sw.format_table(results)
    assert table.splitlines()[0].split()[:2] == ["network.n_heads", "TCR"] and len(table.splitlines()) == 4


@pytest.mark.slow
def test_ray_tune_sweep_on_a_local_cluster(tmp_path, ray_cluster, capsys):
    """Two trials of a few hundred steps each, run by Ray Tune on a head node at 127.0.0.1;
    the driver shows the same progress as the local loop, one count per finished trial."""
    p = _write(tmp_path, BASE.replace("steps = 20", "steps = 300") + GRID)
    path, results = sw.run_sweep(sw.load_config(p), out=tmp_path / "out", address=ray_cluster,
                                 log=lambda msg: None)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("sweep (ray): ")]
    assert lines and lines[-1].startswith("sweep (ray): 2/2 (100%)"), lines
    _check_results(results, path, [2, 3])
    assert results["ray"] == {"address": ray_cluster}
    assert (path.parent / "ray" / "tune").is_dir()  # Ray Tune's own experiment folder
    for t in results["trials"]:
        assert json.loads((Path(t["run"]) / "config.json").read_text())["learner"]["max_steps"] == 300
