"""Shape-annotated tensor types, checked at call time.

Public functions annotate their tensors as ``Float[Tensor, "B R S 3"]`` (jaxtyping) and are
decorated with :func:`shaped`, which checks dtypes and that named dimensions agree across
arguments and results. Tests exercise these checks on every public function they call.
"""

from beartype import beartype
from jaxtyping import Bool, Float, Int, UInt8, jaxtyped
from torch import Tensor


def shaped(function):
    """Check the jaxtyping annotations of ``function`` on every call."""
    return jaxtyped(typechecker=beartype)(function)


__all__ = ["Bool", "Float", "Int", "Tensor", "UInt8", "shaped"]
