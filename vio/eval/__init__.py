"""Trajectory evaluation: association, alignment (SE(3), Sim(3), position+yaw), ATE, RPE, NEES,
reports, plots and batch runs (see ``docs/evaluation.md``).

The entry point is :func:`evaluate`; it returns an :class:`EvalResult` whose ``to_dict()`` is the
stable JSON form (schema ``vio.eval/1``).
"""

from vio.eval.align import Alignment, AlignmentError, align_posyaw, fit_alignment, umeyama
from vio.eval.associate import Association, AssociationError, associate
from vio.eval.evaluate import SCHEMA, EvalResult, evaluate, load_estimate, load_reference
from vio.eval.metrics import Nees, RpeSet, ate_errors, error_stats, nees, rpe

__all__ = ["Alignment", "AlignmentError", "Association", "AssociationError", "EvalResult", "Nees", "RpeSet",
           "SCHEMA", "align_posyaw", "fit_alignment", "associate", "ate_errors", "error_stats", "evaluate",
           "load_estimate", "load_reference", "nees", "rpe", "umeyama"]
