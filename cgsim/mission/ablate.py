"""Ablations of a mission, as in the paper's tables: a registry of variant families.

    rows, table = run_ablation(load_mission("tiny"), "packet-loss", "runs/ablate")

Families (``ABLATIONS``; extend with :func:`register_ablation`):

- ``imu``: IMU pre-integration vs constant-velocity motion prior (paper Table 5 style), twice:
  with the constant-velocity prediction's own pose term (``tracking.gn_motion_prior_sigma_*``,
  the default, which data without a gyroscope needs) and without it, as in the paper's ablation
  (the prediction only starts the alignment).
- ``dynamic-kf``: dynamic keyframing on vs off.
- ``packet-loss``: 0 / 10 / 30 / 50 % i.i.d. loss on every link.
- ``depth-model``: simulated (noisy, labelled) vs oracle (ground-truth) depth.
- ``realism``: the realism presets of ``cgsim.sim.realism.list_presets()`` (clean, phone,
  harsh), then each camera / IMU knob alone at its harsh strength (``camera.<knob>``,
  ``imu.<knob>``), through the mission's ``realism`` field; "not available yet" in a
  checkout without the presets.

Each variant is a deterministic run of the varied mission in ``OUT/<family>/<variant>/``;
variants run in worker processes when ``workers > 1`` (cgsim.mission.sweep).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

__all__ = ["Ablation", "ABLATIONS", "register_ablation", "ablation_names", "variants", "run_ablation",
           "AblationUnavailable"]


class AblationUnavailable(RuntimeError):
    """The family exists but cannot run yet (the message says why)."""


@dataclass(frozen=True)
class Ablation:
    """A family of variants: ``make(spec) -> [(label, varied spec), ...]``; ``available() ->
    (ok, reason)``."""

    name: str
    description: str
    make: Callable
    available: Callable[[], tuple[bool, str]] = lambda: (True, "")


ABLATIONS: dict[str, Ablation] = {}


def register_ablation(name: str, description: str, make: Callable,
                      available: Callable[[], tuple[bool, str]] | None = None) -> None:
    """Add (or replace) an ablation family."""
    ABLATIONS[name] = Ablation(name, description, make, available or (lambda: (True, "")))


def ablation_names() -> list[str]:
    return list(ABLATIONS)


def _models(spec, **kw):
    return spec.with_(models=replace(spec.models, **kw))


def _with_slam(spec, section: str, **fields):
    """``spec`` with SlamConfig overrides ``slam.<section>.<field>`` added on top of its own."""
    slam = {k: dict(v) if isinstance(v, dict) else v for k, v in (spec.slam or {}).items()}
    slam[section] = {**slam.get(section, {}), **fields}
    return spec.with_(slam=slam)


def _imu(spec):
    cv = _models(spec, motion_prior="constant_velocity")
    return [("IMU pre-integration", _models(spec, motion_prior="imu")),
            ("constant velocity", cv),
            # the paper's ablation: the constant-velocity prediction only starts the alignment (no
            # pose term for it, tracking.gn_motion_prior_sigma_* = 0)
            ("constant velocity, no pose term (the paper's)",
             _with_slam(cv, "tracking", gn_motion_prior_sigma_translation_m=0.0, gn_motion_prior_sigma_rotation_rad=0.0))]


def _dynamic_kf(spec):
    return [("dynamic KF on", spec.with_(collab=replace(spec.collab, dynamic_keyframing=True))),
            ("dynamic KF off", spec.with_(collab=replace(spec.collab, dynamic_keyframing=False)))]


def _packet_loss(spec, rates=(0.0, 0.1, 0.3, 0.5)):
    out = []
    for p in rates:
        links = {k: {f: v for f, v in d.items() if f not in ("loss", "burst", "burst_p")} for k, d in spec.network.links.items()}
        default = {k: v for k, v in spec.network.default.items() if k not in ("burst", "burst_p")}
        default["loss"] = p
        out.append((f"loss {int(round(100 * p))}%", spec.with_(network=replace(spec.network, default=default, links=links))))
    return out


def _depth(spec):
    return [("simulated depth", _models(spec, depth="simulated")),
            ("oracle depth", _models(spec, depth="oracle"))]


def _realism_available() -> tuple[bool, str]:
    try:
        from cgsim.sim import realism  # the camera-realism work
        from cgsim.sim.world import WorldConfig
    except ImportError:
        return False, "not available yet: camera-realism presets (cgsim.sim.realism) do not exist in this checkout"
    from dataclasses import fields

    if not hasattr(realism, "list_presets") or "preset" not in {f.name for f in fields(WorldConfig)}:
        return False, "not available yet: cgsim.sim.realism.list_presets / WorldConfig.preset missing"
    return True, ""


def _realism(spec, knobs: bool = True):
    """clean / phone / harsh, then (``knobs``) every camera and IMU knob alone at its harsh
    strength (``cgsim.sim.realism.knob_preset_names``), so a user sees what breaks the system."""
    from cgsim.sim import realism

    names = list(realism.list_presets())
    if knobs and hasattr(realism, "knob_preset_names"):
        names += realism.knob_preset_names()
    return [(f"realism {p}", spec.with_(realism=p)) for p in names]


register_ablation("imu", "IMU pre-integration vs constant-velocity motion prior", _imu)
register_ablation("dynamic-kf", "dynamic keyframing on vs off", _dynamic_kf)
register_ablation("packet-loss", "packet loss 0 / 10 / 30 / 50 % on every link", _packet_loss)
register_ablation("depth-model", "simulated vs oracle depth", _depth)
register_ablation("realism", "realism presets clean / phone / harsh and each camera / IMU knob alone "
                  "(harsh strength)", _realism, _realism_available)


def variants(spec, what: str) -> list[tuple[str, object]]:
    """The (label, spec) variants of family ``what``; raises KeyError / AblationUnavailable."""
    if what not in ABLATIONS:
        raise KeyError(f"unknown ablation {what!r}; known: {', '.join(ABLATIONS)}")
    a = ABLATIONS[what]
    ok, why = a.available()
    if not ok:
        raise AblationUnavailable(f"ablation {what!r}: {why}")
    return a.make(spec)


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in s.lower()).strip("-")


def run_ablation(spec, what: str, out_dir: str | Path, workers: int = 1, progress: bool = True,
                 record: bool = False) -> tuple[list[dict], str]:
    """Run every variant; returns (rows, Markdown table). Also writes OUT/<what>/ablation.{csv,md}."""
    from cgsim.mission.sweep import Job, run_jobs, write_table

    out = Path(out_dir) / what
    jobs = [Job(label, s, str(out / _slug(label)), record=record) for label, s in variants(spec, what)]
    rows = run_jobs(jobs, workers=workers, progress=progress)
    _, md_p, md = write_table(rows, out, stem="ablation")
    if what == "realism":
        md += "\n" + realism_details(rows)
        md_p.write_text(md)
    header = f"Ablation `{what}` of mission `{spec.name}` (seed {spec.seed}): {ABLATIONS[what].description}\n\n"
    return rows, header + md


def realism_details(rows: list[dict]) -> str:
    """Per-variant detail read back from each run's metrics.json: per-agent ATE (SE(3) and
    Sim(3)), PSNR, frames delivered (drops lower it), keyframes, and the alignment error of
    merged agent pairs against ground truth (median translation / rotation; "-" without
    pairs, e.g. a single-agent mission)."""
    import json
    import math

    def cell(v, scale=1.0, nd=2):
        return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{float(v) * scale:.{nd}f}"

    def median(xs):
        xs = sorted(x for x in xs if isinstance(x, (int, float)) and math.isfinite(x))
        return None if not xs else (xs[len(xs) // 2] if len(xs) % 2 else 0.5 * (xs[len(xs) // 2 - 1] + xs[len(xs) // 2]))

    head = ("| run | agent ATE SE3 [cm] | agent ATE Sim3 [cm] | Sim3 scale | PSNR [dB] | frames | KFs | "
            "pairs merged | align err [cm] | align err [deg] |")
    lines = ["Per-agent detail (mean over agents) and alignment error of merged pairs:", "", head,
             "|" + "|".join("---" for _ in range(head.count("|") - 1)) + "|"]
    for r in rows:
        try:
            m = json.loads((Path(r["run_dir"]) / "metrics.json").read_text())
        except (OSError, ValueError, KeyError):
            lines.append(f"| {r.get('label')} | " + " | ".join(["-"] * 9) + " |")
            continue
        ag = list(m.get("agents", {}).values())

        def mean(k):
            xs = [a.get(k) for a in ag if isinstance(a.get(k), (int, float)) and math.isfinite(a.get(k))]
            return sum(xs) / len(xs) if xs else None

        merged = [p for p in m.get("pairs", []) if p.get("merged")]
        lines.append(" | ".join([
            f"| {r.get('label')}", cell(mean("ate_rmse_m"), 100), cell(mean("ate_rmse_sim3_m"), 100),
            cell(mean("sim3_scale"), 1, 3), cell(mean("psnr_db"), 1, 1), cell(mean("frames"), 1, 0),
            cell(mean("keyframes"), 1, 0), str(len(merged)),
            cell(median([p.get("trans_err_m") for p in merged]), 100),
            cell(median([p.get("rot_err_deg") for p in merged]), 1)]) + " |")
    return "\n".join(lines) + "\n"
