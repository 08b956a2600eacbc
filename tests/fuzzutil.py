"""Shared pieces of the property-based fuzz tests (``tests/test_fuzz_*.py``, docs/fuzzing.md).

The property every reader must satisfy: any input either parses into a valid object (whose
invariants the test then checks), or raises the reader's own error type - a ``ValueError``
subclass such as ``companion.errors.InputError`` - with a non-empty message that names the source
and the reason.  Any other exception (KeyError, IndexError, TypeError, OverflowError,
UnicodeDecodeError, struct.error, a numpy error...) escapes the test and hypothesis shrinks it.

Example counts are small by default so the fuzz suite stays within its CI budget; set
``WARY_FUZZ_EXAMPLES=N`` to run N examples in every fuzz test instead (e.g. 5000 overnight).
Hypothesis's example database is off (``database=None``): nothing is written into the checkout.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

FUZZ_EXAMPLES_ENV = "WARY_FUZZ_EXAMPLES"
T = TypeVar("T")


def fuzz_examples(default: int) -> int:
    """``default``, or the count in ``$WARY_FUZZ_EXAMPLES`` when that is set (a positive int)."""
    raw = os.environ.get(FUZZ_EXAMPLES_ENV, "").strip()
    if not raw:
        return default
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"{FUZZ_EXAMPLES_ENV}={raw!r}: expected a positive integer") from None
    if n < 1:
        raise ValueError(f"{FUZZ_EXAMPLES_ENV}={raw!r}: expected a positive integer")
    return n


def fuzz_settings(default_examples: int) -> settings:
    """Per-test hypothesis settings: no deadline (the machine is shared), no database."""
    return settings(
        max_examples=fuzz_examples(default_examples),
        deadline=None,
        database=None,
        suppress_health_check=[
            HealthCheck.too_slow,
            HealthCheck.data_too_large,
            HealthCheck.filter_too_much,
            HealthCheck.function_scoped_fixture,
        ],
    )


def assert_clean_rejection(exc: BaseException, error_type: type, *mentions: str) -> str:
    """``exc`` is ``error_type`` (a ValueError subclass) with a message naming each of
    ``mentions`` (the source path, a field, a line...).  Returns the message."""
    assert issubclass(error_type, ValueError)
    assert isinstance(exc, error_type), f"{type(exc).__name__} is not {error_type.__name__}: {exc}"
    msg = str(exc)
    assert msg.strip(), f"{type(exc).__name__} with an empty message"
    assert "\n" not in msg.strip(), f"the message is not one line: {msg!r}"
    for m in mentions:
        assert m in msg, f"message {msg!r} does not mention {m!r}"
    return msg


def check_reader(
    load: Callable[[], T], error_type: type, invariants: Callable[[T], None], *mentions: str
) -> T | None:
    """The property: ``load()`` gives an object satisfying ``invariants``, or raises
    ``error_type`` with a one-line message naming ``mentions``.  Returns the object or None."""
    try:
        obj = load()
    except error_type as exc:
        assert_clean_rejection(exc, error_type, *mentions)
        return None
    invariants(obj)
    return obj


# ----------------------------------------------------------------------------- byte mutations

#: One edit of a byte string: (kind, position fraction, payload).
_edit = st.tuples(
    st.sampled_from(["flip", "set", "delete", "insert", "truncate", "duplicate"]),
    st.floats(0.0, 1.0, allow_nan=False),
    st.binary(min_size=1, max_size=16),
    st.integers(0, 7),
)


def mutate(data: bytes, edits: list[tuple[str, float, bytes, int]]) -> bytes:
    """Apply ``edits`` (from :data:`edits`) to ``data``: bit flips, overwrites, deletions,
    insertions, truncations and duplicated spans, each at a position given as a fraction."""
    b = bytearray(data)
    for kind, frac, payload, bit in edits:
        i = min(int(frac * len(b)), max(len(b) - 1, 0))
        if kind == "flip" and b:
            b[i] ^= 1 << bit
        elif kind == "set" and b:
            b[i : i + len(payload)] = payload[: len(b) - i]
        elif kind == "delete":
            del b[i : i + len(payload)]
        elif kind == "insert":
            b[i:i] = payload
        elif kind == "truncate":
            del b[i:]
        elif kind == "duplicate":
            b[i:i] = b[i : i + 4 * len(payload)]
    return bytes(b)


edits = st.lists(_edit, min_size=1, max_size=6)

#: Numbers a hostile file may hold: edge floats, huge ints, bools (which are ints in Python).
nasty_numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(),
    st.integers(min_value=10**300, max_value=10**400),
    st.sampled_from([0, -0.0, 1e-310, 5e-324, 1.7976931348623157e308, -1e308, 2**63, -(2**64)]),
    st.booleans(),
)


#: JSON/TOML-like values: scalars, lists and tables, nested.
def _containers(inner: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    return st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5)


json_values = st.recursive(
    st.none() | nasty_numbers | st.text(max_size=20), _containers, max_leaves=20
)


def replace_at(tree: Any, path: list[Any], value: Any) -> Any:
    """A deep copy of ``tree`` (dicts and lists) with the item at ``path`` set to ``value``."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(tree, dict):
        out = dict(tree)
        out[head] = replace_at(tree.get(head), rest, value)
        return out
    if isinstance(tree, list):
        out_l = list(tree)
        out_l[head] = replace_at(tree[head], rest, value)
        return out_l
    return value


def paths(tree: Any, prefix: tuple[Any, ...] = ()) -> list[list[Any]]:
    """Every path to an item in a tree of dicts and lists (for :func:`replace_at`)."""
    out: list[list[Any]] = []
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.append([*prefix, k])
            out.extend(paths(v, (*prefix, k)))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out.append([*prefix, i])
            out.extend(paths(v, (*prefix, i)))
    return out


def delete_at(tree: Any, path: list[Any]) -> Any:
    """A copy of ``tree`` without the item at ``path`` (a dict key or a list element)."""
    if len(path) == 1:
        if isinstance(tree, dict):
            return {k: v for k, v in tree.items() if k != path[0]}
        if isinstance(tree, list):
            return [v for i, v in enumerate(tree) if i != path[0]]
        return tree
    head = path[0]
    if isinstance(tree, dict):
        return {**tree, head: delete_at(tree[head], path[1:])}
    if isinstance(tree, list):
        out = list(tree)
        out[head] = delete_at(tree[head], path[1:])
        return out
    return tree


@st.composite
def tree_mutations(draw: st.DrawFn, tree: Any, values: st.SearchStrategy[Any] = json_values) -> Any:
    """``tree`` with 1-3 items replaced by arbitrary values, deleted, or given extra keys."""
    out = tree
    for _ in range(draw(st.integers(1, 3))):
        ps = paths(out)
        if not ps:
            return draw(values)
        p = draw(st.sampled_from(ps))
        op = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if op == "replace":
            out = replace_at(out, p, draw(values))
        elif op == "delete":
            out = delete_at(out, p)
        elif isinstance(out, dict):
            out = {**out, draw(st.text(min_size=1, max_size=8)): draw(values)}
    return out
