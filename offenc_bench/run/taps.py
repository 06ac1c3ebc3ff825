"""The feature-tap contract check: an encoder's output holds the taps it claims, and each means what it says.

The harness calls :func:`check_taps` on every encoder's first forward pass (so a third party's encoder is
held to the same rule as ours), and the encoder tests call it on every built-in. Rules:

* ``fmap`` is required, float, rank 5 ``(B, C, T', H', W')``; ``proj`` is optional, float, rank 2 ``(B, D)``;
  both have the clips' batch size; no other tap names.
* A state encoder (``observation="state"``, the ``state`` control) returns exactly one tap, ``state``, float,
  rank 2 ``(B, D)``.
* ``proj`` is a *learned* projection, never a pooling of ``fmap``: when ``D == C`` and ``proj`` equals the
  mean or the max of ``fmap`` over ``(T', H', W')`` (to float tolerance), the check fails. Such a tap
  would make the ``pro1d`` heads read exactly what ``avg1d`` reads: two rows of a board measuring one thing.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from offenc_bench.contracts import TAP_RANKS

#: Relative tolerance under which ``proj`` counts as equal to a pooling of ``fmap``.
POOLING_RTOL = 1e-4


def pooled_fmaps(fmap: torch.Tensor) -> dict[str, torch.Tensor]:
    """The global poolings of ``fmap`` over ``(T', H', W')`` a ``proj`` tap must not be: ``{"mean", "max"}``."""
    flat = fmap.float().flatten(2)
    return {"mean": flat.mean(dim=2), "max": flat.amax(dim=2)}


def pooling_of_fmap(taps: Mapping[str, torch.Tensor]) -> str | None:
    """The name of the pooling of ``fmap`` that ``proj`` equals, or None (also when there is no ``proj``)."""
    if "proj" not in taps or "fmap" not in taps:
        return None
    proj, fmap = taps["proj"].float(), taps["fmap"]
    if proj.shape != fmap.shape[:2]:
        return None
    for name, pooled in pooled_fmaps(fmap).items():
        scale = pooled.abs().max().clamp_min(1e-12)
        if ((proj - pooled).abs().max() / scale).item() <= POOLING_RTOL:
            return name
    return None


def check_taps(
    taps: Mapping[str, torch.Tensor], batch: int | None = None, *, who: str = "the encoder",
    observation: str = "frames",
) -> None:
    """Raise ``ValueError`` (naming ``who`` and the rule) unless ``taps`` follows the tap contract above for
    an encoder of ``observation`` (``"frames"`` or ``"state"``)."""
    if not isinstance(taps, Mapping):
        raise ValueError(f"{who} must return a mapping of feature taps {{'fmap': ..., 'proj': ...}}, "
                         f"got {type(taps).__name__}")
    allowed = {"state"} if observation == "state" else set(TAP_RANKS) - {"state"}
    unknown = sorted(set(taps) - allowed)
    if unknown:
        raise ValueError(f"{who} returned taps {unknown} that an encoder of {observation} does not return; "
                         f"its taps are {sorted(allowed)}")
    required = "state" if observation == "state" else "fmap"
    if required not in taps:
        what = "(B, D), the one tap of a state encoder" if observation == "state" else \
            "(B, C, T', H', W'), the tap every encoder returns"
        raise ValueError(f"{who}'s output lacks {required!r} {what}")
    for name, tensor in taps.items():
        rank = TAP_RANKS[name]
        if not isinstance(tensor, torch.Tensor) or not tensor.is_floating_point() or tensor.dim() != rank:
            got = tuple(tensor.shape) if isinstance(tensor, torch.Tensor) else type(tensor).__name__
            raise ValueError(f"{who}'s tap {name!r} must be a float tensor of rank {rank} (batch first), got {got}")
        if batch is not None and tensor.shape[0] != batch:
            raise ValueError(f"{who}'s tap {name!r} has batch {tensor.shape[0]}, the clips had {batch}")
    pooling = pooling_of_fmap(taps)
    if pooling is not None:
        raise ValueError(
            f"{who}'s 'proj' is the global {pooling} of 'fmap', not a learned projection: a 'proj' head would "
            "read exactly what an 'fmap'-average head reads. Return no 'proj' tap when the encoder has no "
            "learned projection layer (heads that read 'proj' are then refused on it)"
        )
