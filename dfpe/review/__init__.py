"""Two-annotator review (DESIGN §7): second-pass sampling, blind comparison, disputes,
consensus and the agreement report.

The pure parts (``arrays``, ``matching``, ``compare``, ``agreement``, ``causes``,
``sampling``) work on numpy arrays and know nothing of the store; ``workflow`` drives the
store's review tables and ``report`` summarises a whole project.
"""

from .agreement import cohen_kappa, confusion, kappa_from_confusion
from .arrays import FruitArrays
from .causes import Cause, cause_names
from .compare import Comparison, DisputeSpec, PairMetrics, Thresholds, compare_batch, compare_fruits
from .sampling import ReviewError, check_reviewer, select_second_pass

__all__ = [
    "Cause",
    "Comparison",
    "DisputeSpec",
    "FruitArrays",
    "PairMetrics",
    "ReviewError",
    "Thresholds",
    "cause_names",
    "check_reviewer",
    "cohen_kappa",
    "compare_batch",
    "compare_fruits",
    "confusion",
    "kappa_from_confusion",
    "select_second_pass",
]
