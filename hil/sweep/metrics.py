"""The metrics a sweep collects per point, named as in the run summary (hil.experiment.summary,
hil.experiment.metrics, docs/control.md): the arm metrics of every phase with a target
(`final_error_m`, `path_deviation_m`, `tracking_error_m`, `peak_speed_mps`, `reach_time_s`,
`reached`) as the worst over every arm and phase (the largest; `reached`: all reached), or
over one arm's phases with its name first (`left.path_deviation_m`); and the run-wide ones:
`saturated_ticks`, `ticks`, `duration_s` and the dual-arm metrics (`distance_variation_frac`,
`sag_m`, `clearance_m`, ...)."""

from drivers.rig import ARMS

ARM_METRICS = ("final_error_m", "path_deviation_m", "tracking_error_m", "peak_speed_mps",
               "reach_time_s", "reached")
RUN_METRICS = ("saturated_ticks", "ticks", "duration_s")
DUAL_ARM_METRICS = ("string_length_m", "distance_min_m", "distance_max_m", "distance_mean_m",
                    "distance_variation_frac", "distance_shortfall_m", "sag_m",
                    "arm_clearance_m", "clearance_m", "string_clearance_m", "link_clearance_m")


def metric_names() -> list[str]:
    """Every metric over the whole run (the default of a spec without `metrics`)."""
    return [*ARM_METRICS, *RUN_METRICS, *DUAL_ARM_METRICS]


def check_metric(name: str) -> str | None:
    """Why `name` is not a metric, or None."""
    arm, _, metric = name.rpartition(".")
    if arm and arm not in ARMS:
        return f"unknown arm {arm!r} in {name!r} (arms: {', '.join(ARMS)})"
    if arm and metric not in ARM_METRICS:
        return f"{metric!r} is not an arm metric ({', '.join(ARM_METRICS)})"
    if metric not in metric_names():
        return f"unknown metric {name!r} (known: {', '.join(metric_names())})"
    return None


def metric_value(summary: dict, name: str):
    """The metric `name` of a run's summary: a number, a bool, or None where the run has
    none (no phase with a target for that arm, no string, no obstacle)."""
    arm, _, metric = name.rpartition(".")
    if metric in RUN_METRICS:
        return summary[metric]
    if metric in DUAL_ARM_METRICS:
        return summary["dual_arm"].get(metric)
    values = [m[metric] for phase in summary["phases"] for a, m in phase["arms"].items()
              if arm in ("", a)]
    if metric == "reached":
        return all(values) if values else None
    values = [v for v in values if v is not None]
    return max(values) if values else None
