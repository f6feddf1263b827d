"""The paper's published numbers (Tables 4–7 of ``paper/amlm-bipso-calibration.md``) as data.

Used only to print the published values beside the measured ones; nothing is
computed from them except the consistency notes of :func:`bench.reporting.report.build_report`.
Units as in the paper: lengths in mm, angles in degrees, times in seconds. The
paper's "Std" column is its eq. 32, which is the mean absolute error, so it is
stored under ``mae``.
"""

from __future__ import annotations

import pandas as pd

METHOD_NAMES = {
    "M1": "EKF",
    "M2": "LM",
    "M3": "PSO",
    "M4": "UKF-VSLM",
    "M5": "EKF-ICMA-ES",
    "M6": "LM-BASA",
    "M7": "AMLM",
    "M8": "BIPSO",
    "M9": "AMLM-BIPSO",
}
"""Table 4: the compared methods by paper id."""

# Table 6: item, RMSE, "Std" (eq. 32, = MAE), Max (mm), Time (s); "-" (no time) for Before.
_TABLE6 = [
    ("Before", 2.177, 2.006, 3.99, None),
    ("M1", 0.604, 0.483, 1.676, 89.635),
    ("M2", 0.452, 0.372, 1.032, 87.512),
    ("M3", 0.581, 0.459, 1.647, 140.216),
    ("M4", 0.412, 0.337, 0.988, 92.147),
    ("M5", 0.43, 0.352, 1.017, 120.643),
    ("M6", 0.401, 0.328, 0.965, 106.215),
    ("M7", 0.372, 0.306, 0.911, 92.156),
    ("M8", 0.489, 0.395, 1.236, 160.258),
    ("M9", 0.332, 0.272, 0.840, 110.218),
]

# Table 7: M9 versus each other method, R+, R-, two-sided p as printed.
_TABLE7 = [
    ("M1", 55, 0, 0.002),
    ("M2", 55, 0, 0.002),
    ("M3", 55, 0, 0.002),
    ("M4", 55, 0, 0.002),
    ("M5", 55, 0, 0.002),
    ("M6", 55, 0, 0.002),
    ("M7", 51, 4, 0.0273),
    ("M8", 55, 0, 0.002),
]

# Table 5: the DH table identified by AMLM-BIPSO; theta is printed as the offset added to q_i.
_TABLE5 = [
    (1, -2.951, 295.699, -90.757, 2.016),
    (2, 267.839, 1.178, 0.217, -87.023),
    (3, 71.236, 0.118, -89.581, 0.117),
    (4, -2.754, 306.181, 90.179, -0.173),
    (5, -0.837, -0.312, -90.148, 0.044),
    (6, 0.152, 73.615, 0.154, -2.138),
]

# Table 2: the nominal IRB 120 table the deviations of Table 5 are measured from.
_TABLE2 = [
    (1, 0.0, 290.0, -90.0, 0.0),
    (2, 270.0, 0.0, 0.0, -90.0),
    (3, 70.0, 0.0, -90.0, 0.0),
    (4, 0.0, 302.0, 90.0, 0.0),
    (5, 0.0, 0.0, -90.0, 0.0),
    (6, 0.0, 72.0, 0.0, 0.0),
]

BOUNDS = {"length_mm": 5.0, "angle_deg": 8.0}
"""The deviation bounds the paper states ("Experimental verifications"): ±5 mm, ±8°."""

PAPER_REFERENCE = "M9"
"""The method every comparison of Table 7 is made against."""

PAPER_CASES = 10
"""Cases per method in the paper's experiment (so Table 7's R+ + R− = 55)."""


def table6() -> pd.DataFrame:
    """Published Table 6, index ``item`` ("Before", "M1".."M9"), columns rmse, mae, max, seconds."""
    return pd.DataFrame(_TABLE6, columns=["item", "rmse", "mae", "max", "seconds"]).set_index("item")


def table7() -> pd.DataFrame:
    """Published Table 7, index ``other`` ("M1".."M8"), columns r_plus, r_minus, p (M9 versus other)."""
    return pd.DataFrame(_TABLE7, columns=["other", "r_plus", "r_minus", "p"]).set_index("other")


def table2() -> pd.DataFrame:
    """Published Table 2 (nominal DH of the IRB 120), same layout as :func:`table5`."""
    return pd.DataFrame(_TABLE2, columns=["joint", "a_mm", "d_mm", "alpha_deg", "theta_offset_deg"]).set_index("joint")


def table5() -> pd.DataFrame:
    """Published Table 5, index ``joint`` 1..6, columns a_mm, d_mm, alpha_deg, theta_offset_deg."""
    return pd.DataFrame(_TABLE5, columns=["joint", "a_mm", "d_mm", "alpha_deg", "theta_offset_deg"]).set_index("joint")


def table5_deviations() -> pd.DataFrame:
    """Table 5 minus Table 2: the deviations the paper identified (mm, degrees)."""
    return table5() - table2()
