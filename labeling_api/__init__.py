"""The annotator side of the ground station: a lease-based labelling queue over REST
(``/labeling/...``), the annotator web page (``/labeling/``) and the operator's label export
(``/missions/{id}/labels``). The app includes :data:`labeling_api.router.router`."""

from labeling_api.answers import Answer, AnswerOutcome, MaskOutcome, submit_answers, submit_mask
from labeling_api.progress import progress
from labeling_api.queue import HeldTask, hold_lease, lease_next_task, release_task

__all__ = [
    "Answer",
    "AnswerOutcome",
    "HeldTask",
    "MaskOutcome",
    "hold_lease",
    "lease_next_task",
    "progress",
    "release_task",
    "submit_answers",
    "submit_mask",
]
