"""PPO's gradient in closed form: an accelerator for small MLPs, and nothing else.

The loss itself lives in ``physiflow.rl.ppo`` as named terms that autograd differentiates.
For networks as small as CartPole's (two 64x64 MLPs, minibatches of 64) autograd's
per-operation bookkeeping costs more than the arithmetic, so here the same gradient is written
out by the chain rule: each term's derivative with respect to the model's outputs
(log pi(a|s), the entropy H, V(s)), then back through the action distribution and the layers.

It covers what it knows and says what it does not (``unsupported``): every loss term with a
non-zero weight must bring a closed form (``LossTerm.closed_form``, the functions below), and
the model must be an ``ActorCritic`` built of ``Linear``, ``Tanh``, ``ReLU`` and ``ELU``
layers; otherwise PPO uses autograd. Tests check the two paths agree
(``tests/rl/test_pieces.py``). Conventions at the kinks are autograd's: clamp passes the
gradient on its boundary, min and max split it evenly on a tie.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from physiflow.core import importance_ratio
from physiflow.rl.models import MLP, ActorCritic

if TYPE_CHECKING:
    from physiflow.rl.ppo import LossInputs, LossTerm
    from physiflow.rl.storage import Batch

Grads = dict[str, Tensor]
"""A term's derivative with respect to the model's outputs, by the name of the output in
``LossInputs``: ``log_probs``, ``entropy``, ``values``, ``actor_out`` (the Gaussian's mean)."""

KNOWN_LAYERS = (nn.Linear, nn.Tanh, nn.ReLU, nn.ELU)


# -- the loss terms' derivatives with respect to the model's outputs -----------------------


def clipped_surrogate(x: LossInputs) -> tuple[Tensor, Grads]:
    """(L^CLIP, dL^CLIP/d log pi(a_t|s_t)) for the batch mean.

    d log r_t / d log pi = 1, so this is the derivative in log r_t, which equals r_t dL/dr_t:
    r_t A_t / n where the min takes the unclipped term or r_t lies inside [1 - eps, 1 + eps],
    and 0 where it takes the flat, clipped one (the text's "lock")."""
    ratio = importance_ratio(x.log_probs, x.batch.log_probs)
    unclipped = ratio * x.advantages
    clipped = torch.clamp(ratio, 1.0 - x.clip_eps, 1.0 + x.clip_eps) * x.advantages
    # Inside the range the two terms are equal and both pass the gradient (the tie splits it
    # evenly); outside it they are equal only where A_t = 0.
    live = unclipped <= clipped
    objective = torch.where(live, unclipped, clipped).mean()
    return objective, {"log_probs": torch.where(live, unclipped, 0.0) / ratio.numel()}


def value_loss(x: LossInputs) -> tuple[Tensor, Grads]:
    """(L^VF, dL^VF/dV(s_t)) for the batch mean: 2 (V - R_t) / n, or with the value clip that
    of the larger error (0 where the clipped value is taken and held at its bound)."""
    values, returns, old_values = x.values, x.batch.returns, x.old_values
    n = values.numel()
    error = values - returns
    if old_values is None:
        return (error * error).mean(), {"values": error * (2.0 / n)}
    delta = values - old_values
    clipped_error = old_values + torch.clamp(delta, -x.clip_eps, x.clip_eps) - returns
    inside = (delta >= -x.clip_eps) & (delta <= x.clip_eps)
    squared, clipped_squared = error * error, clipped_error * clipped_error
    # Inside the clip the two errors agree up to rounding; whichever is larger passes its own.
    larger = squared >= clipped_squared
    loss = torch.where(larger, squared, clipped_squared).mean()
    grad = torch.where(larger, error, torch.where(inside, clipped_error, 0.0))
    return loss, {"values": grad * (2.0 / n)}


def mean_entropy(x: LossInputs) -> tuple[Tensor, Grads]:
    """(mean H, dH/dH_t = 1/n)."""
    n = x.entropy.numel()
    return x.entropy.mean(), {"entropy": torch.full_like(x.entropy, 1.0 / n)}


def out_of_bounds(x: LossInputs, center: Tensor, half: Tensor) -> tuple[Tensor, Grads]:
    """(mean_n sum_i e_i^2 with e = max(|mu - c| / h - 1, 0), its derivative in the mean
    2 e sign(mu - c) / (h n))."""
    offset = x.actor_out - center
    excess = torch.relu(offset.abs() / half - 1.0)
    n = offset.shape[0]
    loss = (excess * excess).sum(-1).mean()
    return loss, {"actor_out": 2.0 * excess * torch.sign(offset) / (half * n)}


def output_grads(
    terms: list[LossTerm], active: list[LossTerm], x: LossInputs
) -> tuple[dict[str, Tensor], Grads]:
    """The value of every term, and d loss/d output for loss = sum(weight * term) over
    ``active``, from each active term's closed form."""
    values, grads = {}, {}
    for term in terms:
        if term not in active:
            values[term.name] = term.fn(x)
            continue
        values[term.name], term_grads = term.closed_form(x)
        for key, g in term_grads.items():
            grads[key] = grads[key] + term.weight * g if key in grads else term.weight * g
    return values, grads


# -- the accelerator --------------------------------------------------------------------------


def _parts(model: ActorCritic) -> dict[str, nn.Module]:
    if model.trunk is not None:
        return {"trunk": model.trunk, "actor": model.actor, "critic": model.critic}
    return {"actor": model.actor, "critic": model.critic}


def _layers(module: nn.Module) -> list[nn.Module]:
    return [module] if type(module) is nn.Linear else list(module)


def unsupported(model: nn.Module, terms: list[LossTerm]) -> str | None:
    """Why the closed form cannot differentiate this loss for this model, or None if it can."""
    if type(model) is not ActorCritic:
        return f"the model is a {type(model).__name__}, not an ActorCritic"
    for term in terms:
        if term.weight != 0 and term.closed_form is None:
            return f"loss term {term.name!r} has no closed form"
    for name, part in _parts(model).items():
        if type(part) not in (MLP, nn.Sequential, nn.Linear):
            return f"the {name} is a {type(part).__name__}, not an MLP"
        for layer in _layers(part):
            if type(layer) not in KNOWN_LAYERS:
                return f"layer {type(layer).__name__} in the {name} has no closed form"
    return None


# A layer as the closed form runs it: (kind, weight, bias, alpha). Resolved once when the
# accelerator is built (the layers were checked then), so no module attribute lookups per call.
Op = tuple[str, "nn.Parameter | None", "nn.Parameter | None", float]


def _op(layer: nn.Module) -> Op:
    if type(layer) is nn.Linear:
        return ("linear", layer.weight, layer.bias, 0.0)
    if type(layer) is nn.Tanh:
        return ("tanh", None, None, 0.0)
    if type(layer) is nn.ReLU:
        return ("relu", None, None, 0.0)
    return ("elu", None, None, float(layer.alpha))


def _forward(ops: list[Op], x: Tensor) -> list[Tensor]:
    """The input and every layer's output."""
    outs = [x]
    for kind, weight, bias, alpha in ops:
        if kind == "linear":
            x = nn.functional.linear(x, weight, bias)
        elif kind == "tanh":
            x = torch.tanh(x)
        elif kind == "relu":
            x = torch.relu(x)
        else:
            x = nn.functional.elu(x, alpha)
        outs.append(x)
    return outs


def _backward(ops: list[Op], outs: list[Tensor], grad: Tensor, input_grad: bool) -> Tensor | None:
    """Backpropagate ``grad`` (d/d the last output) through the pass ``outs``: sets each
    parameter's ``.grad``; returns d/d the input if ``input_grad``."""
    for i in range(len(ops) - 1, -1, -1):
        (kind, weight, bias, alpha), x, y = ops[i], outs[i], outs[i + 1]
        if kind == "linear":
            weight.grad = grad.t().mm(x)
            if bias is not None:
                bias.grad = grad.sum(0)
            if i == 0 and not input_grad:
                return None
            grad = grad.mm(weight)
        # the activations' derivatives from their outputs y: tanh' = 1 - y^2,
        # relu' = [y > 0], elu' = 1 above 0 and y + alpha below
        elif kind == "tanh":
            grad = torch.ops.aten.tanh_backward(grad, y)
        elif kind == "relu":
            grad = torch.ops.aten.threshold_backward(grad, y, 0.0)
        else:
            grad = torch.ops.aten.elu_backward(grad, alpha, 1.0, 1.0, True, y)
    return grad


class ClosedForm:
    """PPO's gradient for an ``ActorCritic`` that ``unsupported`` accepted."""

    def __init__(self, model: ActorCritic):
        self.model = model
        self.layers = {
            name: [_op(layer) for layer in _layers(part)] for name, part in _parts(model).items()
        }

    @torch.no_grad()
    def gradients(
        self, mb: Batch, terms: list[LossTerm], active: list[LossTerm], inputs
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Set every parameter's ``.grad`` to that of sum(term.weight * term) over ``active``,
        leaving ``.grad`` None where autograd would (parameters the loss does not reach);
        return log pi(a|s) and the value of every term in ``terms``. ``inputs(out, log_probs,
        entropy, values)`` builds the terms' ``LossInputs``."""
        model, spec = self.model, self.model.spec
        cache: dict[str, list[Tensor]] = {}
        if model.trunk is not None:
            cache["trunk"] = _forward(self.layers["trunk"], model._cat(mb.obs, spec.actor_obs))
            cache["actor"] = _forward(self.layers["actor"], cache["trunk"][-1])
            cache["critic"] = _forward(self.layers["critic"], cache["trunk"][-1])
        else:
            cache["actor"] = _forward(self.layers["actor"], model._cat(mb.obs, spec.actor_obs))
            cache["critic"] = _forward(self.layers["critic"], model._cat(mb.obs, spec.critic_obs))
        out, values = cache["actor"][-1], cache["critic"][-1].squeeze(-1)
        if model.discrete:
            log_p = torch.log_softmax(out, dim=-1)
            p = log_p.exp()
            log_probs = log_p.gather(-1, mb.actions.long().unsqueeze(-1)).squeeze(-1)
            entropy = -(p * log_p).sum(-1)
        else:
            log_probs, entropy = model.log_prob_entropy(out, mb.actions)
        x = inputs(out, log_probs, entropy, values)

        term_values, grads = output_grads(terms, active, x)

        g_out = grads.get("actor_out")
        if "log_probs" in grads or "entropy" in grads:
            g_log_prob = grads.get("log_probs", torch.zeros_like(log_probs))
            g_entropy = grads.get("entropy")
            if model.discrete:
                g_out = _categorical_backward(log_p, p, mb.actions, g_log_prob, g_entropy)
            else:
                bounds = (model.act_low, model.act_high) if model.clip else None
                g_mean, model.log_std.grad = _gaussian_backward(
                    out, model.log_std, mb.actions, g_log_prob, g_entropy, bounds
                )
                g_out = g_mean if g_out is None else g_out + g_mean
        shared = model.trunk is not None
        g_trunk = None
        if g_out is not None:
            g_trunk = _backward(self.layers["actor"], cache["actor"], g_out, shared)
        if "values" in grads:
            g_v = grads["values"].unsqueeze(-1)
            g_v = _backward(self.layers["critic"], cache["critic"], g_v, shared)
            g_trunk = g_v if g_trunk is None else g_trunk + g_v
        if g_trunk is not None:
            _backward(self.layers["trunk"], cache["trunk"], g_trunk, False)
        return log_probs, term_values


def _categorical_backward(
    log_p: Tensor, p: Tensor, actions: Tensor, g_log_prob: Tensor, g_entropy: Tensor | None
) -> Tensor:
    """d/d logits of sum_i g_log_prob_i log pi(a_i|s_i) + g_entropy_i H_i, from the
    log-softmax and softmax: d log pi(a)/dz = onehot(a) - p, dH/dz = -p (log p + H)."""
    grad = p * -g_log_prob.unsqueeze(-1)
    grad.scatter_add_(-1, actions.long().unsqueeze(-1), g_log_prob.unsqueeze(-1))
    if g_entropy is not None:
        entropy = -(p * log_p).sum(-1, keepdim=True)
        grad -= p * (log_p + entropy) * g_entropy.unsqueeze(-1)
    return grad


def _gaussian_backward(
    mean: Tensor,
    log_std: Tensor,
    actions: Tensor,
    g_log_prob: Tensor,
    g_entropy: Tensor | None,
    bounds: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """(d/d mean, d/d log_std) of sum_i g_log_prob_i log pi(a_i|s_i) + g_entropy_i H_i:
    d log pi/d mean = z / sigma, d log pi/d log_std = z^2 - 1 with z = (a - mean) / sigma,
    dH/d log_std = 1. With ``bounds`` (the clipped Gaussian), a dimension on its lower bound
    has log pi = log Phi(z): d/d mean = -h(z) / sigma, d/d log_std = -z h(z), with
    h = phi / Phi; on its upper bound log Phi(-z): h(-z) / sigma and z h(-z)."""
    inv_std = torch.exp(-log_std)
    z = (actions - mean) * inv_std
    g = g_log_prob.unsqueeze(-1)
    d_mean, d_log_std = z * inv_std, z * z - 1.0
    if bounds is not None:
        low, high = bounds
        at_low, at_high = actions <= low, actions >= high
        # h(x) = phi(x) / Phi(x), through logs: stable far in the tails
        w = torch.where(at_low, z, -z)
        h = torch.exp(-0.5 * w * w - 0.5 * math.log(2.0 * math.pi) - torch.special.log_ndtr(w))
        edge = at_low | at_high
        sign = torch.where(at_low, -1.0, 1.0)
        d_mean = torch.where(edge, sign * h * inv_std, d_mean)
        d_log_std = torch.where(edge, sign * z * h, d_log_std)
    g_log_std = (g * d_log_std).sum(0)
    if g_entropy is not None:
        g_log_std = g_log_std + g_entropy.sum()
    return g * d_mean, g_log_std
