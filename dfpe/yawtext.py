"""How a signed yaw and its interval read, one wording for the CLI and the app.

The geometry gives the interval of |yaw| a ±σ px labelling error allows; the sign comes from
the fruit's orientation (front +, back −), which the label fixes, so the interval of the
signed yaw is that of |yaw| carried to the yaw's side: ``−43.4° (−46…−41°)``.
"""

from __future__ import annotations

MINUS = "\u2212"


def signed_interval(yaw_deg: float, abs_lo_deg: float, abs_hi_deg: float) -> tuple[float, float]:
    """(low, high) of the signed yaw, low ≤ high."""
    if yaw_deg < 0:
        return -abs_hi_deg, -abs_lo_deg
    return abs_lo_deg, abs_hi_deg


def _num(x: float, digits: int, minus: str) -> str:
    text = f"{x:.{digits}f}"
    if text.lstrip("-").strip("0.") == "":  # -0, -0.0: no sign on a zero
        text = text.lstrip("-")
    return text.replace("-", minus)


def yaw_with_interval(yaw_deg: float, abs_lo_deg: float, abs_hi_deg: float, minus: str = MINUS) -> str:
    """``−43.4° (−46…−41°)``; ``22.0° (17…26°)``."""
    lo, hi = signed_interval(yaw_deg, abs_lo_deg, abs_hi_deg)
    return f"{_num(yaw_deg, 1, minus)}° ({_num(lo, 0, minus)}…{_num(hi, 0, minus)}°)"
