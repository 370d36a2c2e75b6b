"""`preview`: lqg that looks ahead along the known joint law (finite-horizon LQ preview).

lqg tracks a copy of the law whose snug kink is smoothed over +-kink_smoothing_rad: it cannot
follow the kink itself (the motor's speed would have to jump), so it trades the kink's error for
a designed one, 3 dk w / 16 at snug. `preview` keeps that smooth feedforward and adds the LQ
tracker's preview term for the difference delta = T_law - T_smooth between the real law and the
smooth copy: over a horizon of `horizon_s` it predicts the tool angle from the estimated angle,
speed and acceleration (the estimator's own tool model, stepped one period at a time), evaluates
delta there, and adds sum_j g_j delta(k+1+j) to the voltage change, with the gains g_j of the
infinite-horizon LQ tracker (`lqg.preview_gains`) on the same weights. It acts before the kink
and before the torque rise by exactly as much as the quadratic cost finds worth it. Causal: it
knows the law, never the tool's future; a tool that stops before snug leaves a preview that
sees the kink coming only as long as the estimated motion says so.

Same compiled kernel as lqg (`lqg.lqg_update`, its preview block filled), on the two-mass
or the full-chain design. The wider default kink smoothing gives the preview room: the smooth
copy is easy to follow and the preview puts the kink back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jointsim.controllers.base import DesignContext
from jointsim.controllers.design import zoh
from jointsim.controllers.lqg import (
    HAND_TUNED,
    LQGController,
    LQGParams,
    LQProblem,
    preview_gains,
)
from jointsim.controllers.observer import tool_block
from jointsim.params import param, with_defaults

HandTunedLQGParams = with_defaults(
    LQGParams, {key: value for key, value in HAND_TUNED.items() if key != "kink_smoothing_rad"},
    "HandTunedLQGParams")
"""lqg's keys with the weights of before `jointsim design` made lqg's (`HAND_TUNED`), but
for the kink smoothing, which preview sets itself."""


@dataclass(frozen=True)
class PreviewParams(HandTunedLQGParams):
    """The `[controller.preview]` section: lqg's, plus the preview horizon; with lqg's weights
    of before `jointsim design` made lqg's: preview's figures were measured with them, and the
    designed weights, made for lqg's sharper kink smoothing, raise its worst R1 on the
    evaluation matrix from 0.459 to 0.490 Nm."""

    horizon_s: float = param(5e-3, unit="s", lo=0.0, hi=0.1,
                             doc="how far ahead the preview looks along the law")
    kink_smoothing_rad: float = param(3e-2, unit="rad", lo=0.0, hi=1.0,
                                      doc="half width of the smoothed snug kink the feedforward "
                                          "follows (the preview adds the rest)")


class PreviewController(LQGController):
    def __init__(self, context: DesignContext, params: PreviewParams):
        super().__init__(context, params)

    def preview_block(self, problem: LQProblem) -> np.ndarray:
        p, period = self.params, self.context.period_s
        steps = int(round(p.horizon_s / period))
        if steps == 0:
            return np.zeros(1)
        transition, _ = zoh(tool_block(3, 0, p.tool_accel_decay_per_s), np.zeros((3, 1)),
                            period)
        return np.concatenate([[steps], transition.ravel(),
                               preview_gains(problem, p.weight_torque_Nm, steps)])
