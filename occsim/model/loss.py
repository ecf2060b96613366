"""The Scene Informer's training loss (paper, section III), written with ``keras.ops``.

For each occupied anchor with at least one valid future step, the mode whose mean trajectory is
closest to the truth (mean displacement over the valid steps) is chosen: a hard assignment
(MultiPath). That mode is trained by its bivariate-Gaussian negative log-likelihood over the
valid steps, and the mode classifier by cross-entropy towards it. Every real anchor, occupied
or free, trains the occupancy classifier by binary cross-entropy.

Normalisation: the NLL is averaged over an anchor's valid steps, then the NLL and the mode
cross-entropy are averaged over the supervised anchors of the batch, and the occupancy BCE over
its real (non-padded) anchors; so no term's scale depends on how many anchors an example has.
"""

from __future__ import annotations

import math

from keras import ops

LOSS_PARTS = ("total", "regression", "classification", "occupancy")


def gaussian_nll(params, target):
    """Negative log-likelihood of ``target (..., 2)`` under ``params (..., 5)``.

    ``params`` is (mu_x, mu_y, sigma_x, sigma_y, rho) with sigma > 0 and |rho| < 1. Returns
    ``(...)``, including the log(2 pi) constant so that the value is a true NLL (in nats).
    """
    dx = target[..., 0] - params[..., 0]
    dy = target[..., 1] - params[..., 1]
    sx, sy, rho = params[..., 2], params[..., 3], params[..., 4]
    one_minus = 1.0 - rho * rho
    quadratic = (dx * dx / (sx * sx) + dy * dy / (sy * sy) - 2.0 * rho * dx * dy / (sx * sy)) / one_minus
    return math.log(2.0 * math.pi) + ops.log(sx) + ops.log(sy) + 0.5 * ops.log(one_minus) + 0.5 * quadratic


def _masked_mean(values, mask, weight=None):
    # Dividing by max(count, 1) keeps an empty selection at 0 instead of NaN.
    mask = ops.cast(mask, values.dtype) * (1.0 if weight is None else weight)
    return ops.sum(values * mask) / ops.maximum(ops.sum(mask), 1.0)


def scene_informer_loss(
    outputs, batch, occupancy_pos_weight: float = 1.0, weights=(1.0, 1.0, 1.0), occlusion_weight: float = 1.0
):
    """The loss of a padded batch, and its parts.

    ``outputs``: the network's ``occupancy_logit (B, N)``, ``mode_logits (B, N, K)`` and
    ``trajectories (B, N, K, T, 5)``. ``batch``: ``anchor_mask (B, N)``, ``occupied (B, N)``,
    ``target (B, N, T, 2)`` (ego frame, metres) and ``target_mask (B, N, T)``.
    ``occupancy_pos_weight`` multiplies the BCE of occupied anchors; ``weights`` are those of the
    (regression, classification, occupancy) terms; ``occlusion_weight`` weighs an occlusion anchor's
    regression and classification against an observed agent's anchor's (with ``anchor_is_occlusion
    (B, N)`` in the batch).

    Returns a dict of scalars: ``total``, ``regression`` (Gaussian NLL of the assigned mode),
    ``classification`` (mode cross-entropy) and ``occupancy`` (BCE).
    """
    logits = ops.cast(outputs["occupancy_logit"], "float32")
    mode_logits = ops.cast(outputs["mode_logits"], "float32")
    trajectories = ops.cast(outputs["trajectories"], "float32")
    anchor_mask = ops.cast(batch["anchor_mask"], "bool")
    occupied = ops.cast(batch["occupied"], "bool") & anchor_mask
    target = ops.cast(batch["target"], "float32")
    step_mask = ops.cast(batch["target_mask"], "bool") & occupied[..., None]
    step_weight = ops.cast(step_mask, "float32")
    steps = ops.sum(step_weight, axis=-1)
    supervised = steps > 0

    # The assignment is a choice, not a function to differentiate (and the norm's gradient at a
    # zero displacement is not finite).
    offset = ops.stop_gradient(trajectories[..., :2]) - target[:, :, None]
    displacement = ops.sqrt(ops.sum(offset * offset, axis=-1))
    mean_displacement = ops.sum(displacement * step_weight[:, :, None], axis=-1) / ops.maximum(steps[..., None], 1.0)
    best = ops.argmin(mean_displacement, axis=-1)

    chosen = ops.take_along_axis(trajectories, best[:, :, None, None, None], axis=2)[:, :, 0]
    nll = ops.sum(gaussian_nll(chosen, target) * step_weight, axis=-1) / ops.maximum(steps, 1.0)
    weight = None
    if occlusion_weight != 1.0:
        weight = ops.where(ops.cast(batch["anchor_is_occlusion"], "bool"), occlusion_weight, 1.0)
    regression = _masked_mean(nll, supervised, weight)

    chosen_logit = ops.take_along_axis(mode_logits, best[:, :, None], axis=2)[..., 0]
    cross_entropy = ops.logsumexp(mode_logits, axis=-1) - chosen_logit
    classification = _masked_mean(cross_entropy, supervised, weight)

    # log(sigmoid(z)) = -softplus(-z) and log(1 - sigmoid(z)) = -softplus(z), stable for any z.
    label = ops.cast(occupied, "float32")
    bce = occupancy_pos_weight * label * ops.softplus(-logits) + (1.0 - label) * ops.softplus(logits)
    occupancy = _masked_mean(bce, anchor_mask)

    w_reg, w_cls, w_occ = weights
    return {
        "total": w_reg * regression + w_cls * classification + w_occ * occupancy,
        "regression": regression,
        "classification": classification,
        "occupancy": occupancy,
    }
