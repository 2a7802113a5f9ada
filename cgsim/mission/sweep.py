"""Many runs at once: missions x seeds (or ablation variants) in parallel worker processes.

    rows = run_sweep(["tiny", "apartment-two-agents"], seeds=3, out_dir="runs/sweep", workers=2)

Workers are ``concurrent.futures.ProcessPoolExecutor`` processes started with ``spawn``
(no fork of a process holding a GL context, numba threads or torch state). Each job is a
deterministic mission run into its own folder ``OUT/<mission>/seed_<s>/``; one failing job
is recorded as an error row, never ends the sweep. The table goes to ``OUT/sweep.csv`` and
``OUT/sweep.md``. With ``ray_address`` the jobs run as Ray tasks instead (``pip install ray``;
imported only then).
"""

from __future__ import annotations

import csv
import math
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Job", "run_jobs", "run_sweep", "summary_row", "write_table", "SweepError", "ROW_FIELDS"]


class SweepError(RuntimeError):
    """A sweep could not start (e.g. Ray requested but not installed)."""


@dataclass(frozen=True)
class Job:
    """One run: a mission spec (already varied), a label and the run folder."""

    label: str
    spec: object  # cgsim.mission.spec.MissionSpec (picklable)
    out_dir: str
    record: bool = False
    report: bool = True


ROW_FIELDS = ("label", "mission", "seed", "status", "global_ate_rmse_m", "mean_agent_ate_rmse_m",
              "mean_psnr_db", "keyframes", "pairs_merged", "merged_agents", "agents", "bytes_up_total",
              "bytes_down_total", "wall_seconds", "run_dir", "error")


def summary_row(label: str, metrics: dict, run_dir: str) -> dict:
    """One table row from a run's metrics."""
    agents = metrics.get("agents", {})
    ps = [a.get("psnr_db") for a in agents.values() if isinstance(a.get("psnr_db"), float)
          and math.isfinite(a["psnr_db"])]
    return {"label": label, "mission": metrics.get("mission"), "seed": metrics.get("seed"),
            "status": "interrupted" if metrics.get("interrupted") else "ok",
            "global_ate_rmse_m": metrics.get("global_ate_rmse_m"),
            "mean_agent_ate_rmse_m": metrics.get("mean_agent_ate_rmse_m"),
            "mean_psnr_db": sum(ps) / len(ps) if ps else float("nan"),
            "keyframes": sum(int(a.get("keyframes") or 0) for a in agents.values()),
            "pairs_merged": sum(1 for p in metrics.get("pairs", []) if p.get("merged")),
            "merged_agents": len(metrics.get("merged") or []), "agents": len(agents),
            "bytes_up_total": metrics.get("bytes_up_total"), "bytes_down_total": metrics.get("bytes_down_total"),
            "wall_seconds": metrics.get("wall_seconds"), "run_dir": run_dir, "error": ""}


def _run_job(job: Job) -> dict:
    """Worker entry point (top level: picklable under spawn)."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from cgsim.mission.deterministic import run_mission

    t = time.perf_counter()
    try:
        r = run_mission(job.spec, job.out_dir, progress=False, report=job.report, record=job.record)
        return summary_row(job.label, r.metrics, job.out_dir)
    except Exception as exc:  # one bad job is a row, not the end of the sweep
        return {"label": job.label, "mission": getattr(job.spec, "name", "?"), "seed": getattr(job.spec, "seed", None),
                "status": "error", "error": f"{type(exc).__name__}: {exc}".replace("\n", " ")[:500],
                "wall_seconds": time.perf_counter() - t, "run_dir": job.out_dir,
                "traceback": traceback.format_exc()}


def run_jobs(jobs: list[Job], workers: int = 1, ray_address: str | None = None, progress: bool = True) -> list[dict]:
    """Run ``jobs``; rows come back in the jobs' order."""
    if ray_address is not None:
        return _run_ray(jobs, ray_address)
    rows: list[dict | None] = [None] * len(jobs)
    if workers <= 1:
        for i, j in enumerate(jobs):
            if progress:
                print(f"[{i + 1}/{len(jobs)}] {j.label}", flush=True)
            rows[i] = _run_job(j)
        return rows  # type: ignore[return-value]
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=int(workers), mp_context=mp.get_context("spawn")) as pool:
        futs = {pool.submit(_run_job, j): i for i, j in enumerate(jobs)}
        done = 0
        for f in as_completed(futs):
            i = futs[f]
            try:
                rows[i] = f.result()
            except Exception as exc:  # a worker that died (e.g. killed for memory)
                rows[i] = {"label": jobs[i].label, "status": "error", "error": f"worker died: {exc}",
                           "run_dir": jobs[i].out_dir}
            done += 1
            if progress:
                print(f"[{done}/{len(jobs)}] {jobs[i].label}: {rows[i].get('status')}", flush=True)
    return rows  # type: ignore[return-value]


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail in seconds on a HOST:PORT where nothing listens (Ray itself retries for minutes)."""
    if address in ("local", "auto") or "://" in address or ":" not in address:
        return
    import socket

    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except (OSError, ValueError) as exc:
        raise SweepError(f"--ray {address}: cannot connect to a Ray cluster: {exc}") from None


def _run_ray(jobs: list[Job], address: str) -> list[dict]:
    try:
        import ray
    except ImportError:
        raise SweepError("--ray needs the Ray package, which is not installed: pip install ray "
                         "(or pip install 'cgsim[ray]')") from None
    # "local" starts a Ray instance in this process; anything else is a cluster address ("auto", HOST:PORT).
    started_here = not ray.is_initialized()
    _check_reachable(address)
    try:
        if address == "local":
            ray.init(address="local", include_dashboard=False, ignore_reinit_error=True,
                     log_to_driver=False)
        else:
            ray.init(address=address, ignore_reinit_error=True)
    except Exception as exc:  # no cluster at that address, bad address: one clear line
        raise SweepError(f"--ray {address}: cannot connect to a Ray cluster: {exc}") from None
    try:
        # one CPU per mission: a mission is single-threaded numba/torch work
        remote = ray.remote(num_cpus=1)(_run_job)
        return list(ray.get([remote.remote(j) for j in jobs]))
    finally:
        if started_here:
            ray.shutdown()  # a sweep leaves no Ray processes behind


def _fmt(v) -> str:
    if isinstance(v, float):
        return "n/a" if not math.isfinite(v) else f"{v:.4g}"
    return "" if v is None else str(v)


def write_table(rows: list[dict], out_dir: str | Path, stem: str = "sweep") -> tuple[Path, Path, str]:
    """CSV + Markdown of the rows; returns (csv path, md path, markdown text)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_p = out / f"{stem}.csv"
    with open(csv_p, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ROW_FIELDS), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in ROW_FIELDS})
    cols = [("label", "run"), ("status", "status"), ("global_ate_rmse_m", "global ATE [cm]"),
            ("mean_agent_ate_rmse_m", "agent ATE [cm]"), ("mean_psnr_db", "PSNR [dB]"), ("keyframes", "KFs"),
            ("pairs_merged", "pairs merged"), ("bytes_up_total", "up [KB]"), ("wall_seconds", "wall [s]")]
    scale = {"global_ate_rmse_m": 100.0, "mean_agent_ate_rmse_m": 100.0, "bytes_up_total": 1e-3}
    lines = ["| " + " | ".join(c for _, c in cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        cells = []
        for k, _ in cols:
            v = r.get(k)
            if k in scale and isinstance(v, (int, float)) and v is not None:
                v = float(v) * scale[k]
            cells.append(_fmt(v))
        lines.append("| " + " | ".join(cells) + " |")
    errors = [r for r in rows if r.get("status") == "error"]
    for r in errors:
        lines.append(f"\n- {r.get('label')}: {r.get('error')}")
    md = "\n".join(lines) + "\n"
    md_p = out / f"{stem}.md"
    md_p.write_text(md)
    return csv_p, md_p, md


def run_sweep(missions: list[str], seeds: int, out_dir: str | Path, workers: int = 1,
              ray_address: str | None = None, progress: bool = True, seed_start: int = 0) -> list[dict]:
    """Every mission with seeds ``seed_start .. seed_start + seeds - 1``; writes sweep.csv / sweep.md."""
    from cgsim.mission.spec import load_mission

    if seeds < 1:
        raise ValueError(f"seeds: expected >= 1, got {seeds}")
    out = Path(out_dir)
    jobs = []
    for m in missions:
        base = load_mission(m)
        for s in range(seed_start, seed_start + seeds):
            jobs.append(Job(f"{base.name} seed {s}", base.with_(seed=s), str(out / base.name / f"seed_{s}")))
    if ray_address is not None:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise SweepError("--ray needs the Ray package, which is not installed: pip install ray "
                             "(or pip install 'cgsim[ray]')") from None
    rows = run_jobs(jobs, workers, ray_address, progress)
    write_table(rows, out)
    return rows
