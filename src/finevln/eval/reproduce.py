"""Experiments behind the paper's tables: ``experiments/<name>/`` holds an ``experiment.yaml``
(title, seeds, evaluation split) and one YAML per table row (``base:`` a policy config, a
``row:`` record naming policy / budget / method, and the row's overrides).

``run_experiment`` trains and evaluates every row x seed (skipping finished runs, resuming
interrupted ones: training resumes from its last checkpoint, evaluation from its progress
file), appends each finished run to ``results/<name>/summary.json`` and rewrites the report.

Several invocations of the same command (in other terminals, or with other experiments that
share runs) split the work: a run is trained and evaluated under an exclusive lock on its run
directory, a process that finds the lock taken moves on to the next run, and summary rows are
merged into ``summary.json`` under a lock, so no process overwrites another's rows. Rerun the
command once all have finished to pick up rows whose shared run another experiment trained.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from finevln.core.config import ConfigError, apply_overrides, from_dict, load_yaml
from finevln.core.io import atomic_write_json, read_json
from finevln.core.locks import flock as _flock

# The experiment configs ship inside the package (package data), so a wheel install finds them;
# the repository's top-level ``experiments`` is a link to this folder.
EXPERIMENTS_DIR = Path(__file__).resolve().parents[1] / "resources" / "experiments"
ROW_FIELDS = ("policy", "budget", "method")
CLAIM_FIELDS = {"better", "worse", "paper", "budget", "policy"}


@dataclass(frozen=True)
class ExperimentSpec:
    name: str
    title: str
    seeds: tuple[int, ...]
    eval_split: str = "val_unseen"
    eval_workers: int = 2
    eval_limit: int = 0  # 0 = every episode of the split
    max_steps: int = 0  # 0 = the evaluator's default for the data (150 embedded, 500 VLN-CE)
    rows: tuple[Path, ...] = field(default_factory=tuple)
    # The paper's signs, checked in report.md ("Against the paper"): each {better: METHOD, worse:
    # METHOD, paper: "what the paper reports"} with optional budget and policy.
    claims: tuple[dict[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ConfigError(f"experiment {self.name}: needs at least one seed")
        for k, c in enumerate(self.claims):
            if not isinstance(c, dict) or {"better", "worse", "paper"} - set(c) or set(c) - CLAIM_FIELDS:
                raise ConfigError(f"experiment {self.name}: claims[{k}] must be a mapping with better, worse, paper "
                                  f"(optional budget, policy), got {c!r}")
        if not self.rows:
            raise ConfigError(f"experiment {self.name}: no row files next to experiment.yaml")


def experiments_dir(root: str | Path | None = None) -> Path:
    if root is not None:
        return Path(root)
    local = Path.cwd() / "experiments"
    return local if local.is_dir() else EXPERIMENTS_DIR


def known_experiments(root: str | Path | None = None) -> list[str]:
    d = experiments_dir(root)
    return sorted(p.parent.name for p in d.glob("*/experiment.yaml"))


def load_spec(name: str, root: str | Path | None = None) -> ExperimentSpec:
    d = experiments_dir(root) / name
    if not (d / "experiment.yaml").is_file():
        raise ConfigError(f"unknown experiment {name!r}; known experiments: {', '.join(known_experiments(root)) or 'none'}")
    raw = load_yaml(d / "experiment.yaml")
    rows = tuple(sorted(p for p in d.glob("*.yaml") if p.name != "experiment.yaml"))
    raw = {**raw, "name": name, "rows": rows}
    unknown = set(raw) - {f for f in ExperimentSpec.__dataclass_fields__}
    if unknown:
        raise ConfigError(f"{d / 'experiment.yaml'}: unknown field(s) {sorted(unknown)}; known: "
                          f"{sorted(ExperimentSpec.__dataclass_fields__)}")
    raw["seeds"] = tuple(int(s) for s in raw.get("seeds", ()))
    raw["claims"] = tuple(raw.get("claims") or ())
    spec = ExperimentSpec(**raw)
    methods = {(load_yaml(p).get("row") or {}).get("method") for p in rows}
    for k, c in enumerate(spec.claims):  # checked now, not after the experiment has run
        unknown = sorted({c["better"], c["worse"]} - methods)
        if unknown:
            raise ConfigError(f"{d / 'experiment.yaml'}: claims[{k}] names method(s) {unknown} that no row has; "
                              f"rows have {sorted(m for m in methods if m)}")
        if "budget" in c and not isinstance(c["budget"], int):
            raise ConfigError(f"{d / 'experiment.yaml'}: claims[{k}].budget must be an integer, got {c['budget']!r}")
    return spec


def load_row(path: Path, overrides: list[str], seed: int, runs_dir: Path):
    """(row record, ExperimentConfig) of one row file for one seed.

    The run directory is named by the hash of the resolved config, so a row that two tables
    share (the 100% baseline of the budget table and of the branch ablation) trains once."""
    from dataclasses import replace

    from finevln.core.config import run_key
    from finevln.train.config import ExperimentConfig

    raw = load_yaml(path)
    row = raw.pop("row", None)
    if not isinstance(row, dict) or set(ROW_FIELDS) - set(row):
        raise ConfigError(f"{path}: needs a 'row:' mapping with {', '.join(ROW_FIELDS)}")
    raw["name"] = "run"
    raw = apply_overrides(raw, list(overrides) + [f"train.seed={seed}"])
    try:
        cfg = from_dict(ExperimentConfig, raw)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from e
    key = run_key(replace(cfg, output_dir=""))
    cfg = replace(cfg, name=f"run-{key}", output_dir=str(Path(runs_dir) / key))
    return {**row, "row": path.stem}, cfg


def equivalent_keys(cfg: Any) -> set[str]:
    """The keys a run of ``cfg`` (a ``load_row`` config) may be stored under: its run key and the
    keys runs got while the first k ``KEY_NEUTRAL_DEFAULTS`` fields were part of every key."""
    from dataclasses import replace

    from finevln.core.config import KEY_NEUTRAL_DEFAULTS, run_key

    bare = replace(cfg, name="run", output_dir="")
    return {run_key(bare, keep=k) for k in range(len(KEY_NEUTRAL_DEFAULTS) + 1)}


def find_shared(results: Path, spec: ExperimentSpec, limit: int, keys: set[str],
                experiments_root: str | Path | None = None) -> tuple[str, dict[str, Any], dict[str, Any]] | None:
    """A finished row of another table (``results/<other>/summary.json``) whose run has one of
    ``keys`` and was evaluated the same way (split, step limit, episode limit): (table, its summary
    entry, its episodes), so identical rows of two tables share one run even after the run
    directory is gone (the episodes then come from that table's ``episodes.jsonl``)."""
    from finevln.eval.report import collect_episodes
    from finevln.eval.report import run_key as episodes_key

    for other in sorted(results.parent.glob("*/summary.json")):
        if other.parent.resolve() == results.resolve():
            continue
        try:
            ospec = load_spec(other.parent.name, experiments_root)
        except (ConfigError, FileNotFoundError, OSError):
            continue  # results of something that is not an experiment of this checkout
        if (ospec.eval_split, ospec.max_steps, ospec.eval_limit) != (spec.eval_split, spec.max_steps, limit):
            continue
        for r in _read_summary(other):
            if Path(str(r.get("run_dir", ""))).name in keys and r.get("eval_split", spec.eval_split) == spec.eval_split:
                episodes = collect_episodes([r], other.parent / "episodes.jsonl").get(episodes_key(r))
                if episodes and len(episodes) == int(r["episodes"]):
                    return other.parent.name, r, episodes
    return None


def _read_summary(summary_path: Path) -> list[dict[str, Any]]:
    return read_json(summary_path) if summary_path.exists() else []


def add_summary_row(summary_path: Path, entry: dict[str, Any],
                    episodes: dict[str, dict[str, float]] | None = None) -> list[dict[str, Any]]:
    """Merge ``entry`` into ``summary_path`` (replacing the same row and seed) under a lock,
    re-reading the file first so rows written by other processes are kept. ``episodes`` (a row
    reused from another table) are copied into this table's ``episodes.jsonl`` as well: the paired
    statistics need them when the run directory is not on this machine."""
    from finevln.eval.report import collect_episodes, run_key, write_episodes

    with _flock(summary_path.with_name(summary_path.name + ".lock")):
        if episodes is not None:
            cache = summary_path.with_name("episodes.jsonl")
            cached = collect_episodes([], cache)
            cached[run_key(entry)] = episodes
            write_episodes(cached, cache)
        key = (entry["row"], int(entry["seed"]))
        summary = [r for r in _read_summary(summary_path) if (r["row"], int(r["seed"])) != key] + [entry]
        atomic_write_json(summary_path, summary)
    return summary


def ensure_pretraining(name: str, *, overrides: list[str] | None = None, seeds: list[int] | None = None,
                       rows: list[str] | None = None, runs_dir: str | Path = "runs/reproduce",
                       experiments_root: str | Path | None = None, threads: int = 1,
                       log: Callable[[str], None] = print, **_: Any) -> list[Path]:
    """The grounding-pretrained VLMs the experiment's rows start from, built once each before
    any training job starts (they depend on no seed, budget or method)."""
    from finevln.grounding.pretrain import ensure_pretrained_for

    spec = load_spec(name, experiments_root)
    configs = [load_row(p, overrides or [], int((seeds or spec.seeds)[0]), Path(runs_dir))[1]
               for p in spec.rows if rows is None or p.stem in rows]
    return ensure_pretrained_for(configs, log=log, threads=threads)


def run_experiment(
    name: str,
    *,
    overrides: list[str] | None = None,
    seeds: list[int] | None = None,
    rows: list[str] | None = None,
    results_dir: str | Path | None = None,
    runs_dir: str | Path = "runs/reproduce",
    experiments_root: str | Path | None = None,
    eval_limit: int | None = None,
    log: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    from finevln.eval.evaluator import AgentSpec, EvalSettings, evaluate
    from finevln.eval.report import write_report
    from finevln.train.loop import train

    spec = load_spec(name, experiments_root)
    results = Path(results_dir or Path("results") / name)
    results.mkdir(parents=True, exist_ok=True)
    summary_path = results / "summary.json"
    row_files = [p for p in spec.rows if rows is None or p.stem in rows]
    if rows is not None and len(row_files) != len(rows):
        missing = sorted(set(rows) - {p.stem for p in spec.rows})
        raise ConfigError(f"experiment {name}: unknown row(s) {missing}; known: {', '.join(p.stem for p in spec.rows)}")
    seed_list = [int(s) for s in (seeds if seeds is not None else spec.seeds)]
    limit = spec.eval_limit if eval_limit is None else eval_limit
    commands = results / "commands.txt"
    with open(commands, "a") as f:
        f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} finevln reproduce {name} "
                f"--seeds {','.join(map(str, seed_list))}"
                + (f" --rows {','.join(rows)}" if rows else "")
                + (f" --eval-limit {eval_limit}" if eval_limit else "")
                + f" {' '.join(overrides or [])}\n")
    total = len(row_files) * len(seed_list)
    k = 0
    for seed in seed_list:  # seeds outermost: a partial run still has every row at seed 0
        for path in row_files:
            k += 1
            row, cfg = load_row(path, overrides or [], seed, Path(runs_dir))
            run_dir = cfg.run_dir()

            def finished() -> bool:
                return (row["row"], seed) in {(r["row"], int(r["seed"])) for r in _read_summary(summary_path)}

            if finished():
                continue
            shared = find_shared(results, spec, limit, equivalent_keys(cfg), experiments_root)
            if shared is not None:
                table, other, episodes = shared
                entry = {**other, **row, "seed": seed, "shared_with": f"{table}/{other['row']}"}
                add_summary_row(summary_path, entry, episodes)
                log(f"[{k}/{total}] {name}: {row['row']} seed {seed}: the same run as {table}/{other['row']} "
                    f"({other['run_dir']}); its result is reused")
                write_report(_read_summary(summary_path), results, spec.title, claims=spec.claims)
                continue
            with _flock(run_dir / "reproduce.lock", blocking=False) as mine:
                if not mine:
                    log(f"[{k}/{total}] {name}: {row['row']} seed {seed}: {run_dir} is being run by another process; "
                        "skipped here (rerun to collect it)")
                    continue
                if finished():  # another process completed it between the check and the lock
                    continue
                log(f"[{k}/{total}] {name}: {row['row']} seed {seed} -> {run_dir}")
                started = time.time()
                result = train(cfg)  # resumes, or returns at once when the shared run is already trained
                train_s = time.time() - started
                eval_dir = run_dir / f"eval_{spec.eval_split}"
                metrics = evaluate(cfg.data.root, spec.eval_split, eval_dir, AgentSpec("checkpoint", str(run_dir)),
                                   workers=spec.eval_workers, settings=EvalSettings(max_steps=spec.max_steps or None),
                                   limit=limit or None, progress=False)
                entry = {**row, "seed": seed, "episodes": metrics["episodes"],
                         **{m: metrics[m] for m in ("NE", "OS", "SR", "SPL", "nDTW", "sDTW")},
                         "episodes_failed": metrics["episodes_failed"], "train_steps": result.steps,
                         "train_seconds": round(train_s, 1), "eval_seconds": round(time.time() - started - train_s, 1),
                         "run_dir": str(run_dir), "eval_split": spec.eval_split, "eval_dir": str(eval_dir)}
                summary = add_summary_row(summary_path, entry)  # inside the run lock: no second process re-enters
            log(f"    SR {100 * entry['SR']:.1f}  SPL {100 * entry['SPL']:.1f}  NE {entry['NE']:.2f}  "
                f"({entry['episodes']} episodes, train {train_s:.0f}s)")
            write_report(summary, results, spec.title, claims=spec.claims)
    summary = _read_summary(summary_path)
    if summary:
        write_report(summary, results, spec.title, claims=spec.claims)
    return summary
