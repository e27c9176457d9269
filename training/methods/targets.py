"""``targets``: the registration targets themselves, the floor every fitted method sits above."""

from __future__ import annotations

from .base import FittingMethod


class TargetsMethod(FittingMethod):
    """Returns the sample's registration target (given in the start: ``needs_target``)."""

    name = "targets"
    label = "registration targets"
    needs_target = True

    def fit_image(self, image, start):
        if start.alpha is None or start.pose is None:
            raise ValueError("method 'targets': the start carries no registration target")
        return self.result(start.alpha, start.pose, start)
