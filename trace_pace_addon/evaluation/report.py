"""What every evaluation shares: number formatting, writing a results file, and the paper's own numbers
(reference/TRACE.md, "The paper's tables") to print beside ours."""
from __future__ import annotations

from pathlib import Path

# Table 1 (ORCA-Maps, open loop): (guide, method) -> (guidance err, obstacle coll, agent coll, EMD vel,
# EMD lon acc, EMD lat acc); the paper's guidance error of the avoidance rows is their collision rate.
PAPER_TABLE1 = {
    ("none", "TRACE"): (None, 0.050, 0.132, 0.029, 0.008, 0.009),
    ("obstacle", "TRACE-Filter"): (0.018, 0.018, 0.123, 0.019, 0.011, 0.015),
    ("obstacle", "TRACE-Noisy"): (0.015, 0.015, 0.125, 0.021, 0.012, 0.017),
    ("obstacle", "TRACE"): (0.014, 0.014, 0.124, 0.020, 0.011, 0.017),
    ("agent", "TRACE-Filter"): (0.049, 0.050, 0.049, 0.031, 0.012, 0.013),
    ("agent", "TRACE-Noisy"): (0.000, 0.056, 0.000, 0.035, 0.013, 0.012),
    ("agent", "TRACE"): (0.000, 0.058, 0.000, 0.025, 0.010, 0.012),
    ("waypoint", "TRACE-Filter"): (0.333, 0.046, 0.112, 0.044, 0.013, 0.013),
    ("waypoint", "TRACE-Noisy"): (0.129, 0.052, 0.110, 0.067, 0.038, 0.033),
    ("waypoint", "TRACE"): (0.105, 0.048, 0.093, 0.057, 0.013, 0.014),
    ("all three", "TRACE-Filter"): (0.527, 0.023, 0.096, 0.025, 0.014, 0.016),
    ("all three", "TRACE-Noisy"): (0.236, 0.022, 0.017, 0.057, 0.025, 0.022),
    ("all three", "TRACE"): (0.211, 0.021, 0.009, 0.036, 0.007, 0.009),
    ("-", "ground truth"): (None, 0.0, 0.0, None, None, None),  # "the ORCA data has no collisions at all"
}

# Table 2 (nuScenes, closed loop): guidance errors (m) of waypoint, perturbed waypoint and social groups, by our
# model of the same kind and w: "mixed" = TRACE trained on mixed data, "ETH/UCY" = trained on real data only
# (the paper's nuScenes-only model, at w = -0.5).
PAPER_TABLE2 = {("mixed", 0.0): (0.551, 1.129, 0.244), ("mixed", -0.5): (0.366, 0.802, 0.245),
                ("ETH/UCY", -0.5): (0.421, 0.977, 0.287)}


def fmt(v, digits: int = 3) -> str:
    return "-" if v is None or v != v else f"{v:.{digits}f}"


def beside(ours, paper, digits: int = 3) -> str:
    """`ours (paper)`, or just ours where the paper has no number."""
    return fmt(ours, digits) + (f" ({fmt(paper, digits)})" if paper is not None else "")


def write_report(path: Path, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path
