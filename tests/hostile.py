"""Hostile inputs, drawn from one seeded generator: corruptions of a valid cohort file, of a
run directory, and hostile cohort names. Each case is run through the CLI (in process,
click's CliRunner) and classified:

* ``error``: exit code 2 with one ``error: ...`` line on stderr, and nothing written or changed;
* ``correct``: exit code 0 and a result that matches what the input says (a cohort that
  holds exactly the file's values, an explanation identical to the undamaged run's);
* ``traceback``: any other exit, or an exception that escaped;
* ``silent``: exit code 0 with a wrong result, or an error that still wrote or changed files.

tests/test_fuzz.py asserts that a small sample has no traceback and no silent outcome;
benchmarks/bench_hostile.py counts the outcomes on the full corpus.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
from click.testing import CliRunner

from cds.cli import cli

DESCRIPTOR = 'features = ["HR", "MeanBP", "lact"]\nn_actions = 4\nsensitive = ["gender"]\n[limits]\nlact = [0, 30]\n'
FEATURES = ("HR", "MeanBP", "lact")
FILE_CORRUPTIONS = (
    "flip_bytes", "truncate", "drop_column", "type_swap", "nan_cells", "inf_cells", "huge_values", "duplicate_rows",
    "shuffle_rows", "big_ids", "float_ids", "negative_values", "empty", "header_only", "rename_column",
    "bool_garbage", "swap_columns", "unicode_cells", "neighbour_ids", "extra_column",
)
RUN_CORRUPTIONS = (
    "flip_byte", "truncate", "delete", "empty", "json_list", "json_object", "swap_artifact", "append_space",
    "manifest_field", "nan_weights",
)
NAMES = (
    ".", "..", "a/b", "/tmp/cds_abs", "../up", "", " ", "a b", "x" * 129, "x" * 200, "x" * 250, "x" * 255,
    "x" * 256, "x" * 300, "synth_3\n", "ñame", "-rf", ".hidden", "~", "$(touch pwned)", "*", "a:b", "a\\b",
    "synth_3 ", "synth_3/..", "./synth_3", "synth_3/", "CON", "a" * 128, "synth_0", "synth_-1", "synth_3.tmp",
    "..synth", "synth..3", "a\tb", "😀", "synth_3;ls", "%2e%2e", "..\\..", "null\x01",
)


@dataclass
class Outcome:
    case: str
    kind: str  # error, correct, traceback, silent
    detail: str = ""


def snapshot(folder: Path) -> dict[str, bytes]:
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def invoke(args: list[str]):
    res = CliRunner().invoke(cli, args)
    err = [line for line in res.stderr.splitlines() if not line.startswith("warning: ")]
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        return "traceback", f"{type(res.exception).__name__}: {res.exception}"[:200], res
    if res.exit_code == 2:
        ours = len(err) == 1 and err[0].startswith("error: ")
        usage = bool(err) and err[-1].startswith("Error: ")  # click's usage error (e.g. a name read as an option)
        ok = (ours or usage) and res.stdout == ""
        return ("error" if ok else "silent"), (err[-1] if err else "")[:200], res
    if res.exit_code == 0:
        return "ok", "", res
    return "traceback", f"exit {res.exit_code}: {res.output[-200:]}", res


# ----------------------------------------------------------------------------- cohort files
def valid_frame(rng: np.random.Generator, n_stays: int = 6, steps: int = 5) -> pd.DataFrame:
    r = np.arange(n_stays * steps)
    return pd.DataFrame({
        "stay_id": 1000 + r // steps,
        "step": r % steps,
        "HR": np.round(rng.uniform(60, 120, len(r)), 1),
        "MeanBP": np.where(rng.random(len(r)) < 0.2, np.nan, np.round(rng.uniform(50, 90, len(r)), 1)),
        "lact": np.round(rng.uniform(0.5, 6, len(r)), 2),
        "action": rng.integers(0, 4, len(r)),
        "reward": np.where(r % steps == steps - 1, rng.choice([-1.0, 1.0], len(r)), 0.0),
        "terminal": r % steps == steps - 1,
        "gender": np.where((r // steps) % 2 == 0, "F", "M"),
    })


def corrupt_file(df: pd.DataFrame, kind: str, rng: np.random.Generator, folder: Path) -> Path:
    """Write ``df`` damaged by ``kind`` as CSV or Parquet (chosen by ``rng``) into ``folder``."""
    df = df.copy()
    ext = "csv" if rng.random() < 0.6 else "parquet"
    n = len(df)
    rows = rng.choice(n, size=max(1, n // 10), replace=False)
    col = str(rng.choice(["stay_id", "step", "action", "reward", "terminal", *FEATURES, "gender"]))
    if kind == "drop_column":
        df = df.drop(columns=[col])
    elif kind == "type_swap":
        df[col] = df[col].astype(object)
        df.loc[rows, col] = str(rng.choice(["abc", "1,5", "NaN?", "true", "1e400", "--", "0x1F"]))
    elif kind == "nan_cells":
        df[col] = df[col].astype(object)
        df.loc[rows, col] = None
    elif kind == "inf_cells":
        df[col] = df[col].astype(object)
        df.loc[rows, col] = float(rng.choice([np.inf, -np.inf]))
    elif kind == "huge_values":
        df[col] = df[col].astype(object)
        df.loc[rows, col] = float(rng.choice([1e308, -1e308, 1e20, 2.0**63]))
    elif kind == "duplicate_rows":
        df = pd.concat([df, df.iloc[rows]], ignore_index=True)
    elif kind == "shuffle_rows":
        df = df.iloc[rng.permutation(n)].reset_index(drop=True)
    elif kind == "big_ids":
        df["stay_id"] = df["stay_id"].astype(object)
        df.loc[rows, "stay_id"] = int(rng.choice([2**63, 2**64 - 1, 2**70, -(2**63) - 1]))
    elif kind == "float_ids":
        df["stay_id"] = df["stay_id"].astype(float) + float(rng.choice([0.0, 0.5, 2.0**60]))
    elif kind == "neighbour_ids":
        base = 2**53
        df["stay_id"] = base + (df["stay_id"] - 1000)
    elif kind == "negative_values":
        df.loc[rows, col if col in FEATURES else "HR"] = -5.0
    elif kind == "empty":
        df = df.iloc[:0]
    elif kind == "header_only":
        df = df.iloc[:0]
        ext = "csv"
    elif kind == "rename_column":
        df = df.rename(columns={col: col.upper() if col != col.upper() else col.lower() + "_"})
    elif kind == "bool_garbage":
        df["terminal"] = df["terminal"].astype(object)
        df.loc[rows, "terminal"] = str(rng.choice(["maybe", "2", "yes!", ""]))
    elif kind == "swap_columns":
        a, b = rng.choice(list(FEATURES) + ["action", "step"], 2, replace=False)
        df[[a, b]] = df[[b, a]].to_numpy()
    elif kind == "unicode_cells":
        df["gender"] = df["gender"].astype(object)
        df.loc[rows, "gender"] = str(rng.choice(["Ｆ", "<script>", "\u202e", "F\x00"]))
    elif kind == "extra_column":
        df[str(rng.choice(["HR_", "hr", "Stay_id", "notes"]))] = 1.0
    path = folder / f"data.{ext}"
    if ext == "csv":
        df.to_csv(path, index=False)
    else:
        try:
            df.to_parquet(path, index=False)
        except Exception:  # noqa: BLE001 - a frame Arrow cannot type: write it as CSV instead
            path = folder / "data.csv"
            df.to_csv(path, index=False)
    if kind in ("flip_bytes", "truncate"):
        b = bytearray(path.read_bytes())
        if kind == "flip_bytes":
            for i in rng.choice(len(b), size=int(rng.integers(1, 6)), replace=False):
                b[i] ^= int(rng.integers(1, 256))
        else:
            b = b[: int(len(b) * rng.uniform(0.1, 0.95))]
        path.write_bytes(bytes(b))
    return path


def _exact(text: str) -> int | None:
    try:
        d = Decimal(text.strip())
    except (InvalidOperation, ValueError):
        return None
    return int(d) if d.is_finite() and d == d.to_integral_value() else None


def file_outcome(case: str, path: Path, descriptor: Path, home: Path) -> Outcome:
    """Import ``path``; on success the cohort must hold exactly the file's rows and values."""
    before = snapshot(home)
    kind, detail, _ = invoke(["cohort", "import", str(path), "--name", "c", "--format", "transitions",
                              "--descriptor", str(descriptor), "--out", str(home)])
    if kind == "error":
        return Outcome(case, "error" if snapshot(home) == before else "silent", detail)
    if kind != "ok":
        return Outcome(case, kind, detail)
    from cds.cohort.store import load_cohort

    c = load_cohort(home / "c")
    raw = (pd.read_csv(path, dtype=str, keep_default_na=False) if path.suffix == ".csv"
           else pd.read_parquet(path).astype(str))
    want = sorted((_exact(s), _exact(t)) for s, t in zip(raw["stay_id"], raw["step"]))
    got = sorted(zip(c.timeline["stay_id"].tolist(), c.timeline["step"].tolist()))
    if want != got:
        return Outcome(case, "silent", "the cohort's (stay_id, step) pairs differ from the file's")
    tl = c.timeline.set_index(["stay_id", "step"])
    for _, row in raw.iterrows():
        key = (_exact(row["stay_id"]), _exact(row["step"]))
        for f in FEATURES:
            text = str(row[f]).strip()
            x = float(text) if text not in ("", "nan", "None", "<NA>") else np.nan
            y = tl.at[key, f]
            if not (np.isnan(x) and np.isnan(y)) and x != y:
                return Outcome(case, "silent", f"{f} at {key}: file {x}, cohort {y}")
    shutil.rmtree(home / "c")
    return Outcome(case, "correct")


# ----------------------------------------------------------------------------- names
def name_outcome(name: str, home: Path) -> Outcome:
    """``cohort generate NAME --patients 3``: refused with home unchanged, or exactly home/NAME added."""
    before = snapshot(home)
    case = f"name {name[:20]!r}{'...' if len(name) > 20 else ''} ({len(name)} chars)"
    try:
        kind, detail, _ = invoke(["cohort", "generate", name, "--patients", "12", "--out", str(home)])
    except ValueError as exc:  # click refuses some arguments (e.g. NUL) before cds sees them
        return Outcome(case, "error", str(exc))
    after = snapshot(home)
    if kind == "error":
        return Outcome(case, "error" if after == before else "silent", detail)
    if kind != "ok":
        return Outcome(case, kind, detail)
    added = {k for k in after if k not in before}
    kept = all(after.get(k) == v for k, v in before.items())
    if kept and added and all(k.startswith(f"{name}/") for k in added) and f"{name}/cohort.json" in added:
        shutil.rmtree(home / name)
        return Outcome(case, "correct")
    return Outcome(case, "silent", "generate changed files outside home/NAME")


# ----------------------------------------------------------------------------- run directories
def _strip(obj):
    """An explanation without its timings (which differ run to run)."""
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k != "latency_ms"}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def explain_args(run: Path, stay: int) -> list[str]:
    return ["explain", "--run", str(run), "--stay", str(stay), "--step", "0", "--json"]


def reference(run: Path, stay: int) -> dict:
    kind, detail, res = invoke(explain_args(run, stay))
    assert kind == "ok", detail
    return _strip(json.loads(res.stdout))


def corrupt_run(run: Path, kind: str, rng: np.random.Generator) -> str:
    """Damage the copy ``run`` in place; returns what was damaged."""
    m = json.loads((run / "manifest.json").read_text())
    files = sorted(k for k, rel in m["artifacts"].items() if (run / rel).is_file())
    name = str(rng.choice(files + ["manifest"]))
    path = run / ("manifest.json" if name == "manifest" else m["artifacts"][name])
    if kind == "nan_weights":
        from safetensors import safe_open
        from safetensors.torch import load_file, save_file

        path = run / m["artifacts"]["model"]
        with safe_open(str(path), framework="pt") as f:
            md = f.metadata()
        t = load_file(str(path))
        k = sorted(t)[int(rng.integers(len(t)))]
        t[k] = t[k].clone().fill_(float(rng.choice([np.nan, np.inf])))
        save_file(t, str(path), metadata=md)
        return f"{kind} model ({k})"
    b = path.read_bytes()
    if kind == "flip_byte":
        ba = bytearray(b)
        ba[int(rng.integers(len(ba)))] ^= int(rng.integers(1, 256))
        path.write_bytes(bytes(ba))
    elif kind == "truncate":
        path.write_bytes(b[: int(len(b) * rng.uniform(0, 0.9))])
    elif kind == "delete":
        path.unlink()
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "json_list":
        path.write_text("[1, 2, 3]")
    elif kind == "json_object":
        path.write_text('{"version": 1}')
    elif kind == "swap_artifact":
        other = run / m["artifacts"][str(rng.choice([f for f in files if f != name] or files))]
        path.write_bytes(other.read_bytes())
    elif kind == "append_space":
        path.write_bytes(b + b" ")
    elif kind == "manifest_field":
        path = run / "manifest.json"
        field = str(rng.choice(["artifacts", "sha256", "cohort", "config", "run_id"]))
        values = [None, "x", 3, [], {}]
        m[field] = values[int(rng.integers(len(values)))]
        if field == "sha256" and rng.random() < 0.5:
            m[field] = {k: "0" * 64 for k in files}
        path.write_text(json.dumps(m))
        return f"{kind} {field}"
    return f"{kind} {path.name}"


def run_outcome(case: str, run: Path, stay: int, ref: dict) -> Outcome:
    before = snapshot(run)
    kind, detail, res = invoke(explain_args(run, stay))
    if kind == "error":
        return Outcome(case, "error" if snapshot(run) == before else "silent", detail)
    if kind != "ok":
        return Outcome(case, kind, detail)
    try:
        got = _strip(json.loads(res.stdout))
    except ValueError:
        return Outcome(case, "silent", "exit 0 without JSON")
    return Outcome(case, "correct" if got == ref else "silent", "" if got == ref else "explanation changed")


def run_cases(run_dir: Path, work: Path, n: int, seed: int, stay: int,
              progress: Callable[[Outcome], None] | None = None) -> list[Outcome]:
    """``n`` seeded corruptions of copies of ``run_dir`` (checkpoint left out)."""
    rng = np.random.default_rng(seed)
    ref = reference(run_dir, stay)
    out = []
    for i in range(n):
        copy = work / f"run{i}"
        shutil.copytree(run_dir, copy, ignore=shutil.ignore_patterns("checkpoint"))
        what = corrupt_run(copy, RUN_CORRUPTIONS[i % len(RUN_CORRUPTIONS)], rng)
        o = run_outcome(f"run: {what}", copy, stay, ref)
        out.append(o)
        if progress:
            progress(o)
        shutil.rmtree(copy)
    return out


def file_cases(work: Path, n: int, seed: int, progress: Callable[[Outcome], None] | None = None) -> list[Outcome]:
    rng = np.random.default_rng(seed)
    desc = work / "d.toml"
    desc.write_text(DESCRIPTOR)
    out = []
    for i in range(n):
        kind = FILE_CORRUPTIONS[i % len(FILE_CORRUPTIONS)]
        folder = work / f"f{i}"
        folder.mkdir()
        path = corrupt_file(valid_frame(rng), kind, rng, folder)
        o = file_outcome(f"file: {kind} ({path.suffix})", path, desc, work / "home")
        out.append(o)
        if progress:
            progress(o)
        shutil.rmtree(folder)
    return out


def name_cases(work: Path, progress: Callable[[Outcome], None] | None = None) -> list[Outcome]:
    home = work / "names"
    home.mkdir()
    (home / "keep.txt").write_text("a user's file")
    out = []
    for name in NAMES:
        o = name_outcome(name, home)
        out.append(o)
        if progress:
            progress(o)
    return out
