"""Experiments: the paper's tables and every committed pilot. ``experiments/<name>/`` holds an
``experiment.yaml`` (title, seeds, evaluation split, optional ``diagnose:``) and one YAML per
row (``base:`` a policy config, a ``row:`` record naming policy / budget / method, and the
row's overrides).

``run_experiment`` hands every row x seed to the experiment runner (``finevln.runner.jobs``:
skipping finished runs, resuming interrupted ones: training resumes from its last checkpoint,
evaluation from its progress file; ``jobs`` processes), appends each finished run to
``results/<name>/summary.json`` and rewrites the report.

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
from finevln.runner.jobs import add_summary_row, read_summary, summary_has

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
    # Diagnose every run after its evaluation (``finevln diagnose`` against that evaluation;
    # ``DiagnoseOptions`` fields: samples, pairs, probe); None: no diagnosis. A row file may add
    # its own ``diagnose:`` mapping on top.
    diagnose: dict[str, Any] | None = None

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
    if "diagnose" in raw:
        raw["diagnose"] = diagnose_options(raw["diagnose"], d / "experiment.yaml")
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
    if "diagnose" in raw:
        row = {**row, "diagnose": diagnose_options(raw.pop("diagnose"), path)}
    raw["name"] = "run"
    raw = apply_overrides(raw, list(overrides) + [f"train.seed={seed}"])
    try:
        cfg = from_dict(ExperimentConfig, raw)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from e
    key = run_key(replace(cfg, output_dir=""))
    cfg = replace(cfg, name=f"run-{key}", output_dir=str(Path(runs_dir) / key))
    return {**row, "row": path.stem}, cfg


def diagnose_options(raw: Any, where: Path) -> dict[str, Any]:
    """A ``diagnose:`` mapping of an experiment or row file, checked against ``DiagnoseOptions``."""
    from finevln.eval.diagnose import DiagnoseOptions

    known = sorted(DiagnoseOptions.__dataclass_fields__)
    if raw is None:
        return {}
    if not isinstance(raw, dict) or set(raw) - set(known):
        raise ConfigError(f"{where}: diagnose must be a mapping with fields from {known}, got {raw!r}")
    try:
        DiagnoseOptions(**raw)
    except ValueError as e:
        raise ConfigError(f"{where}: diagnose: {e}") from e
    return dict(raw)


def find_shared(results: Path, spec: ExperimentSpec, limit: int, key: str,
                experiments_root: str | Path | None = None) -> tuple[str, dict[str, Any], dict[str, Any]] | None:
    """A finished row of another table (``results/<other>/summary.json``) whose run has the run
    key ``key`` (a ``load_row`` config's run directory name) and was evaluated the same way (split, step limit, episode limit): (table, its summary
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
        for r in read_summary(other):
            if Path(str(r.get("run_dir", ""))).name == key and r.get("eval_split", spec.eval_split) == spec.eval_split:
                episodes = collect_episodes([r], other.parent / "episodes.jsonl").get(episodes_key(r))
                if episodes and len(episodes) == int(r["episodes"]):
                    return other.parent.name, r, episodes
    return None


def ensure_pretraining(name: str, *, overrides: list[str] | None = None, seeds: list[int] | None = None,
                       rows: list[str] | None = None, runs_dir: str | Path = "runs/reproduce",
                       experiments_root: str | Path | None = None, threads: int = 1,
                       log: Callable[[str], None] = print, **_: Any) -> list[Path]:
    """The grounding-pretrained VLMs the experiment's rows start from, built once each before
    any training job starts (they depend on no seed, budget or method)."""
    from finevln.qa_pretraining.pretrain import ensure_pretrained_for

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
    jobs: int = 1,
    log: Callable[[str], None] = print,
) -> list[dict[str, Any]]:
    """Every row x seed of experiment ``name`` through the runner (``jobs`` processes, one thread
    each), then its report; the summary rows and the report are kept up to date as runs finish."""
    from finevln.eval.report import write_report
    from finevln.runner.jobs import run_jobs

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
    with open(results / "commands.txt", "a") as f:
        f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} finevln reproduce {name} "
                f"--seeds {','.join(map(str, seed_list))}"
                + (f" --rows {','.join(rows)}" if rows else "")
                + (f" --eval-limit {eval_limit}" if eval_limit else "")
                + (f" --jobs {jobs}" if jobs > 1 else "")
                + f" {' '.join(overrides or [])}\n")
    pending = experiment_jobs(spec, row_files, seed_list, limit, summary_path, overrides or [], Path(runs_dir),
                              experiments_root, log)

    def finished(job, out) -> None:
        m = out["results"]
        log(f"    {job.label}: SR {100 * m['SR']:.1f}  SPL {100 * m['SPL']:.1f}  NE {m['NE']:.2f}  "
            f"({m['episodes']} episodes, train {out['train_seconds']:.0f}s)")
        write_report(read_summary(summary_path), results, spec.title, claims=spec.claims)

    outcomes = run_jobs(pending, processes=jobs, progress=jobs > 1, log=log, on_result=finished)
    # a run that two rows share was skipped by one of the jobs (the other held its lock): collect it
    again = [j for j, out in zip(pending, outcomes) if out is None and not summary_has(summary_path, j.row)]
    if again and jobs > 1:
        run_jobs(again, processes=1, progress=False, log=log, on_result=finished)
    summary = read_summary(summary_path)
    if summary:
        write_report(summary, results, spec.title, claims=spec.claims)
    return summary


def experiment_jobs(spec: ExperimentSpec, row_files: list[Path], seeds: list[int], limit: int, summary_path: Path,
                    overrides: list[str], runs_dir: Path, experiments_root: str | Path | None,
                    log: Callable[[str], None]) -> list:
    """The runner's jobs for the row x seed runs not yet in ``summary_path``, seeds outermost (a
    partial run still has every row at seed 0); a row another table finished the same way is
    recorded from that table's results instead (``find_shared``)."""
    from finevln.eval.diagnose import DiagnoseOptions
    from finevln.eval.report import write_report
    from finevln.runner.jobs import RunJob

    results, total, k, jobs = summary_path.parent, len(row_files) * len(seeds), 0, []
    for seed in seeds:
        for path in row_files:
            k += 1
            row, cfg = load_row(path, overrides, seed, runs_dir)
            diagnose = {**(spec.diagnose or {}), **(row.pop("diagnose", None) or {})}
            row = {**row, "seed": seed}
            if summary_has(summary_path, row):
                continue
            shared = find_shared(results, spec, limit, Path(cfg.output_dir).name, experiments_root)
            if shared is not None:
                table, other, episodes = shared
                add_summary_row(summary_path, {**other, **row, "shared_with": f"{table}/{other['row']}"}, episodes)
                log(f"[{k}/{total}] {spec.name}: {row['row']} seed {seed}: the same run as {table}/{other['row']} "
                    f"({other['run_dir']}); its result is reused")
                write_report(read_summary(summary_path), results, spec.title, claims=spec.claims)
                continue
            jobs.append(RunJob(f"[{k}/{total}] {spec.name}: {row['row']} seed {seed}", cfg, cfg.data.root,
                               eval_split=spec.eval_split, eval_workers=spec.eval_workers, eval_limit=limit or None,
                               max_steps=spec.max_steps or None, summary=str(summary_path), row=row,
                               diagnose=DiagnoseOptions(**diagnose) if spec.diagnose is not None or diagnose else None))
    return jobs
