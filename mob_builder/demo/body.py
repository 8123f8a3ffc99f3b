"""The body demo motions are designed on and planted with, owned by whoever makes it."""

from __future__ import annotations

from functools import cached_property

from mob_builder.body.base import BodyModel
from mob_builder.demo.walks import Leg, measure_legs


class DemoBody:
    """A body model plus its leg geometry (:func:`~mob_builder.demo.walks.measure_legs`),
    measured on first use and kept as long as this object.

    ``model`` defaults to the embedded mannequin (about 0.6 s to build). There is no shared
    instance: :func:`~mob_builder.demo.write_demo_corpus` makes one per call and passes it to
    every motion, so the body lives exactly as long as that call.
    """

    def __init__(self, model: BodyModel | None = None) -> None:
        if model is None:
            from mob_builder.body import load_body_model

            model = load_body_model("mannequin")
        self.model = model

    @cached_property
    def legs(self) -> dict[str, Leg]:
        """``{"left": Leg, "right": Leg}`` rest geometry of ``model`` (metres)."""
        return measure_legs(self.model)
