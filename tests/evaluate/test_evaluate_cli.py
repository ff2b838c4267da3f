"""`cds evaluate` end to end on a tiny run: JSON shape, rates, the PDF, the baseline cache, bad input."""

import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from pypdf import PdfReader

from cds.cli import cli
from cds.evaluate.evaluate import ERR_BASELINE, ERR_NOISE, POLICY_NAMES

POLICIES = ["hybrid", "ddqn", "clinician", "oracle", "d3rlpy_cql"]
EVAL = ["--episodes", "120", "--baselines", "ddqn,clinician,oracle,d3rlpy_cql", "--noise", "0,0.2",
        "--latency-states", "5", "--n-boot", "20", "--fqe-boot", "5", "--noise-episodes", "60",
        "--regret-episodes", "30", "--follow-up-blocks", "30"]


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    home = tmp_path_factory.mktemp("evaluate")
    env = {"CDS_COHORTS": str(home / "cohorts")}
    runner = CliRunner(env=env)
    r = runner.invoke(cli, ["train", "--cohort", "synth_200", "--steps", "200", "--no-reports", "--eval-repeats", "1",
                            "--out", str(home / "runs")])
    assert r.exit_code == 0, r.output + str(r.exception)
    run = Path(r.output.strip().splitlines()[-1][len("run: "):])
    sweep = home / "results.json"
    sweep.write_text(json.dumps({"config": {}, "trials": [
        {"params": {"network.n_heads": h}, "metrics": {"tcr": t, "tcr_ci": [t - 0.05, t + 0.05], "ss": 0.99,
                                                      "fidelity": 0.7, "latency_ms_p95": 1.2}, "run": "x"}
        for h, t in ((4, 0.5), (8, 0.55))]}))
    r = runner.invoke(cli, ["evaluate", "--run", str(run), *EVAL, "--sweep", str(sweep), "--json"])
    assert r.exit_code == 0, r.output + str(r.exception)
    return run, json.loads(r.stdout), runner


@pytest.mark.slow
def test_json_shape_and_rates(evaluated):
    run, out, _ = evaluated
    assert set(out) >= {"policies", "ope", "noise", "comparison", "scope"}
    assert list(out["policies"]) == POLICIES
    for name, p in out["policies"].items():
        for k in ("tcr", "ss", "er", "survival"):
            assert 0 <= p[k] <= 1, (name, k)
            lo, hi = p["ci"][k]
            assert 0 <= lo <= p[k] <= hi <= 1
        assert p["regret"]["mean"] >= 0 and 0 <= p["regret"]["epsilon_optimal"] <= 1
        assert p["regret"]["episodes"] == 30
        f = p["follow_up"]
        assert f["cap_blocks"] == 30
        assert f["died"] + f["discharged_alive"] + f["in_icu_at_cap"] == pytest.approx(1.0)
        assert f["survival"] <= p["survival"] + 1e-12  # deaths after 72 h only lower it
        assert p["episodes"] == 120 and p["patients"] == out["scope"]["test_patients"]
    assert out["policies"]["oracle"]["ss"] == 1.0
    # the ddqn baseline carries the run's behaviour constraint (BCQ, default preset)
    assert out["policies"]["ddqn"]["constraint"] == "bcq"
    assert out["policies"]["clinician"]["msbe"] is None and out["policies"]["clinician"]["latency_ms"] is None
    for name in ("hybrid", "ddqn", "d3rlpy_cql"):
        assert out["policies"][name]["msbe"] >= 0
        lat = out["policies"][name]["latency_ms"]
        assert 0 < lat["mean"] and lat["n"] == 5
    assert "explanation" in out["policies"]["hybrid"]["latency_ms"]["measures"]
    assert "recommendation only" in out["policies"]["ddqn"]["latency_ms"]["measures"]
    # Table 2 against DDQN: paired over the test patients, no omnibus test
    comp = out["comparison"]
    assert comp["reference"] == "ddqn" and set(comp["metrics"]["tcr"]["rows"]) == set(POLICIES) - {"ddqn"}
    assert comp["n_patients"] == out["scope"]["test_patients"]
    assert "anova" not in comp["metrics"]["tcr"] and "h" in comp["metrics"]["tcr"]["rows"]["hybrid"]
    # noise: every policy but the oracle at each level; level 0 is the main rollout
    noise = out["noise"]
    assert noise["levels"] == [0.0, 0.2] and set(noise["policies"]) == set(POLICIES) - {"oracle"}
    assert noise["episodes"] == 60 and noise["tcr_loss"]["hybrid"]["delta_ci"][0] is not None
    # OPE of the deterministic policies, with the simulator's truth beside each estimate
    assert set(out["ope"]) == {"hybrid", "ddqn", "d3rlpy_cql", "clinician"}
    for e in out["ope"].values():
        assert e["true"] is not None
        for k in ("wis", "wis_clipped", "pdwis", "fqe", "dr"):
            assert e["error_raw"][k] == pytest.approx(e["raw"][k] - e["true"])
            if isinstance(e[k], str):  # refused: no number, no interval, no error
                assert e[k].startswith("insufficient overlap (ESS ") and e[k + "_ci"] is None and e["error"][k] is None
            else:
                assert e["error"][k] == pytest.approx(e[k] - e["true"])
    # the clinicians are the behaviour policy: all weights 1, WIS is their mean logged return
    clin = out["ope"]["clinician"]
    assert clin["ess"] == pytest.approx(clin["n_episodes"]) and clin["wis"] == pytest.approx(clin["behaviour_return"])
    assert out["ope"]["hybrid"]["true"] == pytest.approx(out["policies"]["hybrid"]["value"])
    assert [r["value"] for r in out["sensitivity"]["parameters"]["network.n_heads"]] == [4, 8]


@pytest.mark.slow
def test_artifacts_and_pdf(evaluated):
    run, out, _ = evaluated
    m = json.loads((run / "manifest.json").read_text())
    assert m["artifacts"]["evaluation_json"] == "evaluation.json"
    assert m["artifacts"]["evaluation_pdf"] == "reports/evaluation.pdf"
    assert json.loads((run / "evaluation.json").read_text())["policies"].keys() == out["policies"].keys()
    text = " ".join(p.extract_text() for p in PdfReader(run / "reports" / "evaluation.pdf").pages)
    for name in POLICIES:
        assert name in text, name
    assert "network.n_heads" in text and "Table 2" in text
    # the trained baselines are safetensors, never pickles
    for name in ("ddqn", "d3rlpy_cql"):
        f = run / "baselines" / name / "model.safetensors"
        assert f.is_file() and f.read_bytes()[8:9] == b"{"


@pytest.mark.slow
def test_second_run_uses_the_cache(evaluated):
    run, out, runner = evaluated
    stamps = {n: (run / "baselines" / n / "model.safetensors").stat().st_mtime_ns for n in ("ddqn", "d3rlpy_cql")}
    r = runner.invoke(cli, ["evaluate", "--run", str(run), *EVAL, "--no-ope", "--no-pdf", "--json"])
    assert r.exit_code == 0, r.output + str(r.exception)
    again = json.loads(r.stdout)
    for n in ("ddqn", "d3rlpy_cql"):
        assert again["policies"][n]["cached"] is True
        assert (run / "baselines" / n / "model.safetensors").stat().st_mtime_ns == stamps[n]
        # same weights read back: the same test MSBE and the same rollouts
        assert again["policies"][n]["msbe"] == pytest.approx(out["policies"][n]["msbe"], rel=1e-6)
        assert again["policies"][n]["tcr"] == out["policies"][n]["tcr"]
    assert again["ope"] == {}
    # a cached model whose bytes changed is no cache: it is retrained, never read
    f = run / "baselines" / "ddqn" / "model.safetensors"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0x01
    f.write_bytes(bytes(data))
    r = runner.invoke(cli, ["evaluate", "--run", str(run), *EVAL, "--baselines", "ddqn", "--no-ope", "--no-pdf",
                            "--json"])
    assert r.exit_code == 0, r.output + str(r.exception)
    assert json.loads(r.stdout)["policies"]["ddqn"]["cached"] is False
    assert "no longer match the sha256" in r.stderr


@pytest.mark.parametrize("args, line", [
    (["--baselines", "ddqn,cql"], "error: " + ERR_BASELINE.format(value="cql", choices=", ".join(POLICY_NAMES))),
    (["--noise", "0,0.3,2"], "error: " + ERR_NOISE.format(value="2")),
    (["--noise", "x"], "error: --noise 'x' is not a number in [0, 1]"),
])
def test_bad_input_exit_2(tmp_path, args, line):
    r = CliRunner().invoke(cli, ["evaluate", "--run", str(tmp_path), *args])
    assert r.exit_code == 2
    assert r.stderr.strip() == line
