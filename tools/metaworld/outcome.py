"""What an evaluation report decides, as opposed to what it measures (standard library only, so
tools/results.py can use it): two runs of the same model, backend, episodes and seeds have equal outcomes,
in one process or on Ray with any number of workers."""

# What a run measures rather than decides: left out when two reports are compared for their outcome.
MEASURED = ("url", "latency", "runner", "wall_seconds", "time")
MEASURED_PER_TASK = ("latency", "server_latency")


def outcome(report):
    """The report without its measurements (latencies, wall time, the runner and where it ran)."""
    out = {k: v for k, v in report.items() if k not in MEASURED}
    out["tasks"] = {t: {k: v for k, v in r.items() if k not in MEASURED_PER_TASK} for t, r in report["tasks"].items()}
    return out
