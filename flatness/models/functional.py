"""Networks evaluated straight from their (stacked) functional parameters, without vmap.

A TorchRL loss holds its networks' weights as a ``TensorDictParams``; an ensemble of N
critics holds each weight with a leading ``[N]`` dim. ``vmap`` over a ``TensorDictModule``
evaluates such an ensemble generically, but on a CPU most of an update's time then goes to
the machinery around the matrix products (TensorDict rebuilding, batching rules, copies).
For the plain layer chains this project builds (:mod:`flatness.models.networks`: normalise
→ Linear/activation … → optional tanh), this module reads the *same* parameter tensors and
evaluates the whole ensemble with one batched matrix product per layer
(:class:`StackedLinear`); autograd differentiates it, so gradients land in the loss's own
parameters, optimisers and target updaters are unchanged.

* :func:`plan_of` inspects a network and returns its :class:`Plan` (the parameter keys of
  each layer and the activations), or ``None`` when the network is not such a chain (then
  the caller keeps vmap).
* :func:`run_plan` evaluates a plan on given parameters: stacked (``[N, out, in]``
  weights → output ``[N, batch, out]``) or single (``[out, in]`` → ``[batch, out]``).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> from flatness.models import make_critics
    >>> stats = {"mean": [0.0] * 4, "std": [1.0] * 4}
    >>> critics = make_critics(3, stats, 4, hidden_sizes=[32, 32])
    >>> params = TensorDict.lazy_stack(
    ...     [TensorDict.from_module(c) for c in critics]).contiguous()
    >>> plan = plan_of(critics[0])
    >>> obs, act = torch.randn(5, 4), torch.rand(5, 4) * 2 - 1
    >>> q = run_plan(plan, params, obs, act)          # [3, 5, 1]
    >>> td = TensorDict({"observation": obs, "action": act}, [5])
    >>> torch.allclose(q[1], critics[1](td)["state_action_value"], atol=1e-6)
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn

from flatness.models.networks import Normalize, QValueNet

# parameter-free activations (networks.ACTIVATIONS and the actors' final tanh); the module
# instance itself is applied, so its options (e.g. ELU's alpha) hold
_ACTIVATIONS = (nn.ReLU, nn.Tanh, nn.ELU, nn.SiLU)

Key = tuple[str, ...]


@dataclass(frozen=True)
class Plan:
    """How to evaluate one network from its parameters.

    Attributes:
        in_keys: the tensordict keys the network reads, in its argument order.
        normalize: keys of the observation mean and std (``None``: no normalisation).
        layers: per layer, the weight key, the bias key (or ``None``) and the activation
            module applied after it (or ``None``).
    """

    in_keys: tuple
    normalize: tuple[Key, Key] | None
    layers: tuple[tuple[Key, Key | None, nn.Module | None], ...]


def _chain(modules: list[nn.Module], prefix: Key) -> list | None:
    """Layers of a flat chain of Linear and activation modules, or None if it is not one."""
    layers: list[list] = []
    for name, module in modules:
        if isinstance(module, nn.Linear):
            bias = (*prefix, name, "bias") if module.bias is not None else None
            layers.append([(*prefix, name, "weight"), bias, None])
        elif type(module) in _ACTIVATIONS and layers and layers[-1][2] is None:
            layers[-1][2] = module
        elif isinstance(module, nn.Sequential):  # e.g. TorchRL's MLP inside the actor
            inner = _chain(list(module.named_children()), (*prefix, name))
            if inner is None:
                return None
            layers += inner
        else:
            return None
    return layers


class StackedLinear(torch.autograd.Function):
    """``x @ W.mT + b`` for N stacked members: ``x [N, M, in]``, ``W [N, out, in]``, ``b [N, out]``.

    The same product as ``torch.baddbmm`` with autograd's gradients, written so that each
    gradient comes out in its parameter's own layout (``W``'s ``[N, out, in]``): autograd's
    ``baddbmm`` backward yields the transpose, which costs a copy per weight per step.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None):
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        out = torch.bmm(x, weight.transpose(1, 2))
        return out.add_(bias.unsqueeze(1)) if bias is not None else out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        need_x, need_w, need_b = ctx.needs_input_grad
        grad_x = torch.bmm(grad, weight) if need_x else None
        grad_w = torch.bmm(grad.transpose(1, 2), x) if need_w else None
        grad_b = grad.sum(1) if need_b and ctx.has_bias else None
        return grad_x, grad_w, grad_b


def plan_of(network: nn.Module) -> Plan | None:
    """The :class:`Plan` of a network built by :mod:`flatness.models.networks`, or None.

    Recognised: a ``TensorDictModule`` (``Actor``, ``ValueOperator``) around either a
    :class:`QValueNet` (normalise the observation, concatenate the action, MLP) or an
    ``nn.Sequential`` of an optional :class:`Normalize`, Linear / activation layers and an
    optional final activation. Anything else (dropout, layer norm, a custom module, a
    probabilistic actor) gives None.
    """
    inner = getattr(network, "module", None)
    in_keys = tuple(getattr(network, "in_keys", ()))
    if inner is None or not in_keys:
        return None
    prefix: Key = ("module",)
    if isinstance(inner, QValueNet):
        if len(in_keys) != 2 or not isinstance(inner.normalize, Normalize):
            return None
        normalize = ((*prefix, "normalize", "mean"), (*prefix, "normalize", "std"))
        layers = _chain(list(inner.mlp.named_children()), (*prefix, "mlp"))
    elif isinstance(inner, nn.Sequential):
        if len(in_keys) != 1:
            return None
        children = list(inner.named_children())
        normalize = None
        if children and isinstance(children[0][1], Normalize):
            name = children[0][0]
            normalize = ((*prefix, name, "mean"), (*prefix, name, "std"))
            children = children[1:]
        layers = _chain(children, prefix)
    else:
        return None
    if not layers:
        return None
    return Plan(in_keys, normalize, tuple(tuple(layer) for layer in layers))


def run_plan(plan: Plan, params: TensorDictBase, *inputs: torch.Tensor) -> torch.Tensor:
    """Evaluate ``plan`` with ``params`` on ``inputs`` (the tensors of ``plan.in_keys``).

    Stacked parameters (weights ``[N, out, in]``) give ``[N, batch, out]``: every member on
    the same inputs. Single parameters (``[out, in]``) give ``[batch, out]``. The first input
    is normalised when the plan has a normaliser; a second one (the action) is appended
    unchanged, as :class:`QValueNet` does.
    """
    x = inputs[0]
    if plan.normalize is not None:
        mean, std = (params.get(k) for k in plan.normalize)
        if mean.ndim == 2:  # stacked: [N, dim] -> broadcast over the batch
            mean, std = mean.unsqueeze(-2), std.unsqueeze(-2)
        x = (x - mean) / std
    if len(inputs) > 1:
        rest = [t.expand(*x.shape[:-1], t.shape[-1]) for t in inputs[1:]]
        x = torch.cat((x, *rest), -1)
    for weight_key, bias_key, activation in plan.layers:
        weight = params.get(weight_key)
        bias = params.get(bias_key) if bias_key is not None else None
        if weight.ndim == 3:  # stacked members: one batched product for all of them
            if x.ndim == 2:
                x = x.expand(weight.shape[0], *x.shape)
            x = StackedLinear.apply(x, weight, bias)
        elif bias is None:
            x = x @ weight.t()
        elif x.ndim == 2:
            x = torch.addmm(bias, x, weight.t())
        else:
            x = torch.nn.functional.linear(x, weight, bias)
        if type(activation) is nn.ReLU:
            x = x.relu_()  # in place on the fresh product: no extra buffer, same gradient
        elif activation is not None:
            x = activation(x)
    return x
