"""Signal Temporal Logic for WarehouseSTL: AST, parser, printer and exact robustness.

The fragment (paper §III) is

    φ ::= χ | F[a,b] χ | G[a,b] χ | φ ∧ φ | φ ∨ φ

where χ is a Boolean combination (``and``/``or``) of atoms ``agent in R``, bounds are
integers ``0 ≤ a ≤ b ≤ T`` and temporal operators never nest. Negation, implication and
Until are outside the fragment and rejected by :func:`parse`.

Text syntax::

    F[11,15](agent in C)
    (F[18,28](v in C) or G[19,22](v in B)) and F[14,28](v in B) and F[32,77](v in A)

``and`` binds tighter than ``or``; both are n-ary and case-insensitive and may be written
``&``, ``&&``, ``∧`` / ``|``, ``||``, ``∨``. ``F``/``G`` may be spelled ``eventually``/``always``.
The agent is any identifier and is not stored: ``v in A`` and ``agent in A`` are the same
formula, printed as ``agent in A``.

Exact robustness: ``μ_R`` is the signed distance to region ``R`` (positive inside);
``F`` is the max and ``G`` the min over the closed window ``[t+a, t+b]``, ``and`` is the min
and ``or`` the max; a trajectory satisfies φ iff ``ρ(φ, x, 0) > 0``.
"""

from __future__ import annotations

import re
import types
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from schemas.errors import WarehouseSTLError
from schemas.geometry import Region

FloatArray = NDArray[np.float64]

#: Default planning horizon T.
DEFAULT_HORIZON = 80
#: The four task regions of the warehouse.
DEFAULT_REGIONS: tuple[str, ...] = ("A", "B", "C", "D")
#: Agent name used when printing atoms.
AGENT = "agent"

#: The paper's table columns, in order (see :func:`classify_subset`).
SUBSETS: tuple[str, ...] = ("single-F", "single-G", "only-AND", "only-OR", "and-or")

_KEYWORDS = frozenset({"and", "or", "not", "in", "implies", "until"})


class StlSyntaxError(WarehouseSTLError, ValueError):
    """A formula text that is malformed or outside the STL fragment.

    ``position`` is the 0-based character offset of the offending token in ``text``;
    ``reason`` is the message without the position prefix.
    """

    def __init__(self, reason: str, position: int, text: str = "") -> None:
        super().__init__(f"position {position}: {reason}")
        self.reason = reason
        self.position = position
        self.text = text


# --------------------------------------------------------------------------------------------
# AST


class Formula:
    """Base of every STL formula node; nodes are frozen, hashable and compare structurally."""

    __slots__ = ()
    op: ClassVar[str]

    def subformulas(self) -> tuple[Formula, ...]:
        """Direct children in their fixed order (empty for atoms)."""
        return ()

    def walk(self) -> Iterator[Formula]:
        """All nodes in preorder."""
        yield self
        for child in self.subformulas():
            yield from child.walk()

    @property
    def horizon(self) -> int:
        """The latest time offset the formula looks at: max ``b`` over temporal nodes, else 0."""
        return max((n.b for n in self.walk() if isinstance(n, Temporal)), default=0)

    @property
    def regions(self) -> tuple[str, ...]:
        """Sorted names of the regions used."""
        return tuple(sorted({n.region for n in self.walk() if isinstance(n, Atom)}))

    @property
    def is_temporal_free(self) -> bool:
        """True for a χ formula (no F/G anywhere)."""
        return not any(isinstance(n, Temporal) for n in self.walk())

    def __and__(self, other: Formula) -> And:
        return And((self, other))

    def __or__(self, other: Formula) -> Or:
        return Or((self, other))

    def __str__(self) -> str:
        return _format(self)


@dataclass(frozen=True)
class Atom(Formula):
    """The predicate ``agent in <region>``."""

    region: str  # region name, an identifier such as "A"
    op: ClassVar[str] = "atom"

    def __post_init__(self) -> None:
        if not isinstance(self.region, str) or not self.region.isidentifier():
            raise ValueError(f"atom region must be an identifier, got {self.region!r}")
        if self.region.lower() in _KEYWORDS:
            raise ValueError(f"atom region cannot be the keyword {self.region!r}")


@dataclass(frozen=True)
class _Nary(Formula):
    children: tuple[Formula, ...]  # at least two operands; nested same-op nodes are flattened

    def __post_init__(self) -> None:
        flat: list[Formula] = []
        for child in tuple(self.children):
            if not isinstance(child, Formula):
                raise TypeError(f"{type(self).__name__} operands must be formulas, got {child!r}")
            if type(child) is type(self):
                flat.extend(child.children)  # type: ignore[attr-defined]
            else:
                flat.append(child)
        if len(flat) < 2:
            raise ValueError(f"{type(self).__name__} needs at least 2 operands, got {len(flat)}")
        object.__setattr__(self, "children", tuple(flat))

    def subformulas(self) -> tuple[Formula, ...]:
        return self.children


@dataclass(frozen=True)
class And(_Nary):
    """Conjunction (robustness: min)."""

    op: ClassVar[str] = "and"


@dataclass(frozen=True)
class Or(_Nary):
    """Disjunction (robustness: max)."""

    op: ClassVar[str] = "or"


@dataclass(frozen=True)
class Temporal(Formula):
    """A bounded temporal operator over a temporal-free child (depth ≤ 1)."""

    a: int  # window start offset, 0 ≤ a
    b: int  # window end offset (inclusive), a ≤ b
    child: Formula  # a temporal-free Boolean combination of atoms

    def __post_init__(self) -> None:
        name = type(self).__name__
        for bound in (self.a, self.b):
            if isinstance(bound, bool) or not isinstance(bound, (int, np.integer)):
                raise TypeError(f"{name} bounds must be integers, got {bound!r}")
        object.__setattr__(self, "a", int(self.a))
        object.__setattr__(self, "b", int(self.b))
        if not 0 <= self.a <= self.b:
            raise ValueError(f"{name} bounds must satisfy 0 <= a <= b, got [{self.a},{self.b}]")
        if not isinstance(self.child, Formula):
            raise TypeError(f"{name} operand must be a formula, got {self.child!r}")
        if not self.child.is_temporal_free:
            raise ValueError(f"{name}: temporal operators cannot be nested (depth <= 1)")

    def subformulas(self) -> tuple[Formula, ...]:
        return (self.child,)


@dataclass(frozen=True)
class Eventually(Temporal):
    """``F[a,b] χ``: χ holds at some time of ``[t+a, t+b]`` (robustness: max)."""

    op: ClassVar[str] = "F"


@dataclass(frozen=True)
class Always(Temporal):
    """``G[a,b] χ``: χ holds at every time of ``[t+a, t+b]`` (robustness: min)."""

    op: ClassVar[str] = "G"


# --------------------------------------------------------------------------------------------
# Printer and canonical form


def _format(f: Formula) -> str:
    if isinstance(f, Atom):
        return f"{AGENT} in {f.region}"
    if isinstance(f, Temporal):
        return f"{f.op}[{f.a},{f.b}]({_format(f.child)})"
    if isinstance(f, And):
        return " and ".join(
            f"({_format(c)})" if isinstance(c, Or) else _format(c) for c in f.children
        )
    if isinstance(f, Or):
        return " or ".join(_format(c) for c in f.children)
    raise TypeError(f"not a formula: {f!r}")


def canonical(f: Formula) -> Formula:
    """The same formula with each and/or's operands sorted by their text and duplicates removed.

    Two formulas that differ only by the order or repetition of conjuncts/disjuncts have the
    same canonical form; its text is the corpus's canonical formula key. Idempotent.
    """
    if isinstance(f, Atom):
        return f
    if isinstance(f, Temporal):
        return type(f)(f.a, f.b, canonical(f.child))
    if isinstance(f, _Nary):
        operands: dict[str, Formula] = {}
        for child in f.children:
            c = canonical(child)
            # An operand may collapse into the parent's own operator, e.g. (A and A) or B.
            for part in c.children if type(c) is type(f) else (c,):  # type: ignore[attr-defined]
                operands.setdefault(str(part), part)
        if len(operands) == 1:
            return next(iter(operands.values()))
        return type(f)(tuple(operands[k] for k in sorted(operands)))
    raise TypeError(f"not a formula: {f!r}")


# --------------------------------------------------------------------------------------------
# Parser

_SYMBOLS: tuple[tuple[str, str], ...] = (
    ("<->", "IMPLIES"),
    ("<=>", "IMPLIES"),
    ("&&", "AND"),
    ("||", "OR"),
    ("->", "IMPLIES"),
    ("=>", "IMPLIES"),
    ("&", "AND"),
    ("|", "OR"),
    ("∧", "AND"),
    ("∨", "OR"),
    ("¬", "NOT"),
    ("!", "NOT"),
    ("~", "NOT"),
    ("→", "IMPLIES"),
    ("⇒", "IMPLIES"),
    ("↔", "IMPLIES"),
    ("⇔", "IMPLIES"),
    ("(", "LPAREN"),
    (")", "RPAREN"),
    ("[", "LBRACK"),
    ("]", "RBRACK"),
    (",", "COMMA"),
)
_WORD = re.compile(r"[^\W\d]\w*")
# Numbers are ASCII: int() would also read Arabic-Indic or fullwidth digits.
_NUMBER = re.compile(
    r"[+-]?[0-9]+(\.[0-9]*)?([eE][+-]?[0-9]+)?|[+-]?\.[0-9]+([eE][+-]?[0-9]+)?", re.ASCII
)
_INTEGER = re.compile(r"[+-]?[0-9]+", re.ASCII)
_ASCII_DIGITS = frozenset("0123456789")

#: Deepest nesting of parentheses and operators :func:`parse` accepts (the corpus's formulas
#: nest 3 deep).
MAX_NESTING = 64
#: Most atoms (``agent in R``) a formula may hold (the corpus's formulas hold at most 8).
MAX_ATOMS = 256
#: Most digits of an interval bound (bounds are at most the horizon, 80 in the corpus).
MAX_BOUND_DIGITS = 9
#: Longest formula text (the corpus's are under 200 characters; MAX_ATOMS atoms fit).
MAX_FORMULA_CHARS = 16384


def _temporal_op(word: str) -> str | None:
    """``"F"``/``"G"`` for a temporal operator word, else None."""
    if word in ("F", "G"):
        return word
    return {"eventually": "F", "always": "G"}.get(word.lower())


@dataclass(frozen=True)
class _Tok:
    kind: str  # IDENT, INT, NUMBER, keyword kinds (AND, OR, NOT, IN, IMPLIES, UNTIL), symbols, EOF
    text: str
    pos: int

    def describe(self) -> str:
        if self.kind == "EOF":
            return "end of input"
        if self.kind == "IDENT":
            return f"identifier '{self.text}'"
        return f"'{self.text}'"


def _tokenize(text: str) -> list[_Tok]:
    if len(text) > MAX_FORMULA_CHARS:
        raise StlSyntaxError(
            f"formula text is longer than {MAX_FORMULA_CHARS} characters", MAX_FORMULA_CHARS, text
        )
    toks: list[_Tok] = []
    i, n = 0, len(text)
    while i < n:
        ch = text[i]
        if ch.isspace():
            i += 1
            continue
        m = _WORD.match(text, i)
        if m:
            word = m.group()
            low = word.lower()
            kind = low.upper() if low in _KEYWORDS else "IDENT"
            toks.append(_Tok(kind, word, i))
            i = m.end()
            continue
        m = _NUMBER.match(text, i)
        if m and (
            ch in _ASCII_DIGITS
            or ch == "."
            or (i + 1 < n and (text[i + 1] in _ASCII_DIGITS or text[i + 1] == "."))
        ):
            num = m.group()
            toks.append(_Tok("INT" if _INTEGER.fullmatch(num) else "NUMBER", num, i))
            i = m.end()
            continue
        for sym, kind in _SYMBOLS:
            if text.startswith(sym, i):
                toks.append(_Tok(kind, sym, i))
                i += len(sym)
                break
        else:
            raise StlSyntaxError(f"unexpected character {ch!r}", i, text)
    toks.append(_Tok("EOF", "", n))
    return toks


_EXPECT_FORMULA = "expected a formula ('agent in R', F[a,b](...), G[a,b](...) or '(')"


class _Parser:
    def __init__(self, text: str, horizon: int, regions: frozenset[str] | None) -> None:
        self.text = text
        self.horizon = horizon
        self.regions = regions
        self.toks = _tokenize(text)
        self.i = 0
        self.depth = 0  # open parentheses and operators around the current token
        self.atoms = 0

    # token helpers
    def peek(self, offset: int = 0) -> _Tok:
        return self.toks[min(self.i + offset, len(self.toks) - 1)]

    def take(self) -> _Tok:
        tok = self.toks[self.i]
        self.i = min(self.i + 1, len(self.toks) - 1)
        return tok

    def fail(self, reason: str, tok: _Tok) -> StlSyntaxError:
        return StlSyntaxError(reason, tok.pos, self.text)

    def reject_outside_fragment(self, tok: _Tok) -> None:
        if tok.kind == "NOT":
            raise self.fail(f"negation '{tok.text}' is not allowed in the STL fragment", tok)
        if tok.kind == "IMPLIES":
            raise self.fail(f"implication '{tok.text}' is not allowed in the STL fragment", tok)
        if tok.kind == "UNTIL" or (
            tok.kind == "IDENT" and tok.text == "U" and self.peek(1).kind == "LBRACK"
        ):
            raise self.fail(f"Until '{tok.text}' is not allowed in the STL fragment", tok)

    # grammar
    def parse(self) -> Formula:
        f = self.disjunction(in_temporal=False)
        tok = self.peek()
        if tok.kind != "EOF":
            self.reject_outside_fragment(tok)
            raise self.fail(f"expected 'and', 'or' or end of input, found {tok.describe()}", tok)
        return f

    def disjunction(self, in_temporal: bool) -> Formula:
        parts = [self.conjunction(in_temporal)]
        while self.peek().kind == "OR":
            self.take()
            parts.append(self.conjunction(in_temporal))
        return parts[0] if len(parts) == 1 else Or(tuple(parts))

    def conjunction(self, in_temporal: bool) -> Formula:
        parts = [self.primary(in_temporal)]
        while self.peek().kind == "AND":
            self.take()
            parts.append(self.primary(in_temporal))
        return parts[0] if len(parts) == 1 else And(tuple(parts))

    def primary(self, in_temporal: bool) -> Formula:
        tok = self.peek()
        self.reject_outside_fragment(tok)
        if tok.kind == "LPAREN":
            self.take()
            self.depth += 1
            if self.depth > MAX_NESTING:
                raise self.fail(f"formula nests deeper than {MAX_NESTING} levels", tok)
            inner = self.disjunction(in_temporal)
            close = self.peek()
            if close.kind != "RPAREN":
                self.reject_outside_fragment(close)
                raise self.fail(
                    f"expected ')' to close '(' at position {tok.pos}, found {close.describe()}",
                    close,
                )
            self.take()
            self.depth -= 1
            return inner
        if tok.kind == "IDENT":
            nxt = self.peek(1)
            if nxt.kind == "LBRACK" or (_temporal_op(tok.text) and nxt.kind != "IN"):
                return self.temporal(in_temporal)
            return self.atom()
        if tok.kind == "IN":
            raise self.fail("expected an agent name before 'in'", tok)
        raise self.fail(f"{_EXPECT_FORMULA}, found {tok.describe()}", tok)

    def temporal(self, in_temporal: bool) -> Formula:
        op_tok = self.take()
        op = _temporal_op(op_tok.text)
        if op is None:
            raise self.fail(f"unknown temporal operator '{op_tok.text}' (expected F or G)", op_tok)
        if in_temporal:
            raise self.fail(
                f"temporal operator '{op_tok.text}' nested inside another (depth must be <= 1)",
                op_tok,
            )
        tok = self.take()
        if tok.kind != "LBRACK":
            raise self.fail(f"expected '[' after '{op_tok.text}', found {tok.describe()}", tok)
        a_tok = self.bound("lower")
        tok = self.take()
        if tok.kind != "COMMA":
            raise self.fail(f"expected ',' after interval bound, found {tok.describe()}", tok)
        b_tok = self.bound("upper")
        tok = self.take()
        if tok.kind != "RBRACK":
            raise self.fail(f"expected ']' after interval bound, found {tok.describe()}", tok)
        a, b = int(a_tok.text), int(b_tok.text)
        if a < 0:
            raise self.fail(f"lower bound {a} must be >= 0", a_tok)
        if a > b:
            raise self.fail(f"lower bound {a} exceeds upper bound {b}", a_tok)
        if b > self.horizon:
            raise self.fail(f"upper bound {b} exceeds the horizon {self.horizon}", b_tok)
        child = self.primary(in_temporal=True)
        return (Eventually if op == "F" else Always)(a, b, child)

    def bound(self, which: str) -> _Tok:
        tok = self.take()
        if tok.kind == "NUMBER":
            raise self.fail(f"interval bounds must be integers, found '{tok.text}'", tok)
        if tok.kind != "INT":
            raise self.fail(f"expected integer {which} bound, found {tok.describe()}", tok)
        digits = len(tok.text.lstrip("+-"))
        if digits > MAX_BOUND_DIGITS:
            raise self.fail(f"{which} bound has {digits} digits (at most {MAX_BOUND_DIGITS})", tok)
        return tok

    def atom(self) -> Formula:
        agent = self.take()
        tok = self.take()
        if tok.kind != "IN":
            raise self.fail(
                f"expected 'in' after agent name '{agent.text}', found {tok.describe()}", tok
            )
        reg = self.take()
        if reg.kind != "IDENT":
            raise self.fail(f"expected a region name after 'in', found {reg.describe()}", reg)
        if self.regions is not None and reg.text not in self.regions:
            known = ", ".join(sorted(self.regions))
            raise self.fail(f"unknown region '{reg.text}' (expected one of {known})", reg)
        if not reg.text.isidentifier():
            raise self.fail(f"region name '{reg.text}' is not an identifier", reg)
        self.atoms += 1
        if self.atoms > MAX_ATOMS:
            raise self.fail(f"formula holds more than {MAX_ATOMS} atoms", agent)
        return Atom(reg.text)


def parse(
    text: str,
    *,
    horizon: int = DEFAULT_HORIZON,
    regions: Iterable[str] | None = DEFAULT_REGIONS,
) -> Formula:
    """Parse STL text into a :class:`Formula`, checking the fragment.

    ``horizon`` bounds every interval (``b ≤ horizon``); ``regions`` lists the allowed region
    names (``None`` accepts any identifier). A formula may nest at most :data:`MAX_NESTING`
    levels deep, hold at most :data:`MAX_ATOMS` atoms and :data:`MAX_FORMULA_CHARS`
    characters; a bound has at most :data:`MAX_BOUND_DIGITS` ASCII digits.

    Raises:
        StlSyntaxError: for any text that is not a formula of the fragment within those
            limits, with the position of the first problem (no other error comes from a text).
        TypeError: ``text`` is not a ``str``.
        ValueError: ``horizon`` or ``regions`` are not valid arguments.
    """
    if not isinstance(text, str):
        raise TypeError(f"formula text must be a str, got {type(text).__name__}")
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 0:
        raise ValueError(f"horizon must be a non-negative integer, got {horizon!r}")
    allowed = None if regions is None else frozenset(regions)
    if allowed is not None:
        bad = [r for r in allowed if not r.isidentifier() or r.lower() in _KEYWORDS]
        if bad:
            raise ValueError(f"region names must be identifiers and not keywords, got {bad}")
    return _Parser(text, horizon, allowed).parse()


#: The formulas of the paper's Fig. 3, in this module's syntax.
PAPER_EXAMPLES: tuple[Formula, ...] = tuple(
    parse(s)
    for s in (
        "F[11,15](agent in C)",
        "G[19,22](agent in B)",
        "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)",
        "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)"
        " and F[32,77](agent in A)",
    )
)


# --------------------------------------------------------------------------------------------
# Subsets and structural tokens


def classify_subset(f: Formula) -> str:
    """The paper's subset of a formula, one of :data:`SUBSETS`.

    and/or are counted at every level, inside χ too:

    - ``single-F`` / ``single-G``: the root is F / G and there is no and/or anywhere;
    - ``only-AND``: some ``and`` and no ``or`` (e.g. ``F[1,2](agent in A and agent in B)``);
    - ``only-OR``: some ``or`` and no ``and``;
    - ``and-or``: both.

    A bare atom (no temporal operator, no and/or) belongs to no subset: ``ValueError``.
    """
    kinds = {type(n) for n in f.walk()}
    has_and, has_or = And in kinds, Or in kinds
    if has_and and has_or:
        return "and-or"
    if has_and:
        return "only-AND"
    if has_or:
        return "only-OR"
    if isinstance(f, Eventually):
        return "single-F"
    if isinstance(f, Always):
        return "single-G"
    raise ValueError(f"formula {f} has no temporal operator and no and/or: it is in no subset")


_TOKEN_OPS = ("F", "G", "and", "or", "atom")


@dataclass(frozen=True)
class StlToken:
    """One AST node in preorder (paper Eq. (7)); the ``nodes`` of the ``/task`` message."""

    op: str  # "F", "G", "and", "or" or "atom"
    a: int  # interval start; 0 for non-temporal nodes
    b: int  # interval end (inclusive); 0 for non-temporal nodes
    region: str  # region name for atoms, "" otherwise
    depth: int  # depth in the AST, root 0
    arity: int  # number of children, 0 for atoms

    def __post_init__(self) -> None:
        if self.op not in _TOKEN_OPS:
            raise ValueError(f"token op must be one of {_TOKEN_OPS}, got {self.op!r}")
        if (self.op == "atom") != bool(self.region):
            raise ValueError(f"token region must be set exactly for atoms, got {self}")
        if self.depth < 0 or self.arity < 0 or not 0 <= self.a <= self.b:
            raise ValueError(f"token fields out of range: {self}")


def structural_tokens(f: Formula) -> list[StlToken]:
    """The AST linearised in preorder, children in the AST's fixed order."""
    out: list[StlToken] = []

    def visit(node: Formula, depth: int) -> None:
        if isinstance(node, Atom):
            out.append(StlToken("atom", 0, 0, node.region, depth, 0))
            return
        a, b = (node.a, node.b) if isinstance(node, Temporal) else (0, 0)
        kids = node.subformulas()
        out.append(StlToken(node.op, a, b, "", depth, len(kids)))
        for child in kids:
            visit(child, depth + 1)

    visit(f, 0)
    return out


def formula_from_tokens(tokens: Sequence[StlToken]) -> Formula:
    """Rebuild a formula from its :func:`structural_tokens` (inverse of that function)."""
    pos = 0

    def build(depth: int) -> Formula:
        nonlocal pos
        if pos >= len(tokens):
            raise ValueError(f"token sequence ends early at index {pos}")
        tok = tokens[pos]
        if tok.depth != depth:
            raise ValueError(f"token {pos} has depth {tok.depth}, expected {depth}")
        pos += 1
        if tok.op == "atom":
            return Atom(tok.region)
        kids = [build(depth + 1) for _ in range(tok.arity)]
        if tok.op in ("F", "G"):
            if tok.arity != 1:
                raise ValueError(f"token {pos - 1}: temporal operator needs arity 1")
            return (Eventually if tok.op == "F" else Always)(tok.a, tok.b, kids[0])
        return (And if tok.op == "and" else Or)(tuple(kids))

    f = build(0)
    if pos != len(tokens):
        raise ValueError(f"{len(tokens) - pos} tokens left over after the formula")
    if structural_tokens(f) != list(tokens):
        raise ValueError("tokens do not describe a flattened AST (nested same-op and/or)")
    return f


#: Vocabulary of structural token ids for embedding lookups: 0 is padding, then the
#: operators, then the regions; an atom token is looked up by its region.
TOKEN_VOCAB: Mapping[str, int] = types.MappingProxyType(
    {name: i for i, name in enumerate(("<pad>", "F", "G", "and", "or", *DEFAULT_REGIONS))}
)


def token_id(token: StlToken, vocab: Mapping[str, int] = TOKEN_VOCAB) -> int:
    """The vocabulary id of a token: its operator, or its region for atoms."""
    key = token.region if token.op == "atom" else token.op
    try:
        return vocab[key]
    except KeyError:
        raise ValueError(f"{key!r} is not in the token vocabulary {sorted(vocab)}") from None


# --------------------------------------------------------------------------------------------
# Predicates and exact robustness

RegionsLike = Mapping[str, Region] | Iterable[Region]


def region_map(regions: RegionsLike) -> dict[str, Region]:
    """Normalise a mapping name -> Region or an iterable of Regions to a dict by name."""
    if isinstance(regions, Mapping):
        out = dict(regions)
        for key, reg in out.items():
            if not isinstance(reg, Region):
                raise TypeError(f"region {key!r} is not a Region: {reg!r}")
            if key != reg.name:
                raise ValueError(f"mapping key {key!r} differs from the region's name {reg.name!r}")
        return out
    out = {}
    for reg in regions:
        if not isinstance(reg, Region):
            raise TypeError(f"expected Region objects, got {reg!r}")
        if reg.name in out:
            raise ValueError(f"region {reg.name!r} given twice")
        out[reg.name] = reg
    return out


def predicate_signals(trajectory: ArrayLike, regions: RegionsLike) -> dict[str, FloatArray]:
    """μ of ``agent in R`` over time for each region.

    ``trajectory`` is ``[T+1, 2|3]`` or batched ``[B, T+1, 2|3]`` (positions, optionally yaw);
    the signals are ``[T+1]`` or ``[B, T+1]``.
    """
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim not in (2, 3) or traj.shape[-1] not in (2, 3) or traj.shape[-2] < 1:
        raise ValueError(
            f"trajectory must have shape [T+1, 2|3] or [B, T+1, 2|3], got {traj.shape}"
        )
    xy = traj[..., :2]
    if not np.all(np.isfinite(xy)):
        raise ValueError("trajectory positions must be finite")
    return {name: reg.signed_distance(xy) for name, reg in region_map(regions).items()}


def _prepare_signals(
    formula: Formula, signals: Mapping[str, ArrayLike], t: int
) -> tuple[dict[str, FloatArray], tuple[int, ...]]:
    if not isinstance(formula, Formula):
        raise TypeError(f"expected a Formula, got {formula!r}")
    if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or t < 0:
        raise ValueError(f"t must be a non-negative integer, got {t!r}")
    need = int(t) + formula.horizon + 1
    out: dict[str, FloatArray] = {}
    shape: tuple[int, ...] | None = None
    for name in formula.regions:
        if name not in signals:
            raise ValueError(f"no signal for region {name!r} (signals given: {sorted(signals)})")
        s = np.asarray(signals[name], dtype=np.float64)
        if s.ndim not in (1, 2):
            raise ValueError(f"signal {name!r} must be [T+1] or [B, T+1], got shape {s.shape}")
        if shape is None:
            shape = s.shape
        elif s.shape != shape:
            raise ValueError(f"signal {name!r} has shape {s.shape}, others have {shape}")
        if s.shape[-1] < need:
            raise ValueError(
                f"formula {formula} at t={t} needs signals of length >= {need}, "
                f"got {s.shape[-1]} for region {name!r}"
            )
        out[name] = s
    assert shape is not None  # every formula has at least one atom
    return out, shape[:-1]


def _eval(f: Formula, sig: Mapping[str, FloatArray], start: int, length: int) -> FloatArray:
    """Robustness of ``f`` at times ``start .. start+length-1``, shape ``[..., length]``."""
    if isinstance(f, Atom):
        return sig[f.region][..., start : start + length]
    if isinstance(f, _Nary):
        reduce = np.minimum if isinstance(f, And) else np.maximum
        acc = reduce(
            _eval(f.children[0], sig, start, length), _eval(f.children[1], sig, start, length)
        )
        for child in f.children[2:]:
            reduce(acc, _eval(child, sig, start, length), out=acc)
        return acc
    if isinstance(f, Temporal):
        n = f.b - f.a + 1
        inner = _eval(f.child, sig, start + f.a, length + n - 1)
        windows = (
            inner[..., None, :]
            if length == 1
            else np.lib.stride_tricks.sliding_window_view(inner, n, axis=-1)
        )
        return windows.max(axis=-1) if isinstance(f, Eventually) else windows.min(axis=-1)
    raise TypeError(f"not a formula: {f!r}")


def robustness(
    formula: Formula, signals: Mapping[str, ArrayLike], t: int = 0
) -> float | FloatArray:
    """Exact robustness ρ(φ, x, t).

    ``signals`` maps each region of the formula to μ over time, ``[T+1]`` (gives a float) or
    batched ``[B, T+1]`` (gives ``[B]``). Windows are closed, ``[t+a, t+b]``; signals shorter
    than ``t + horizon + 1`` raise ``ValueError``. NaN in a signal propagates.
    """
    sig, batch = _prepare_signals(formula, signals, t)
    rho = _eval(formula, sig, int(t), 1)[..., 0]
    return float(rho) if not batch else np.array(rho, dtype=np.float64)


def satisfies(
    formula: Formula, signals: Mapping[str, ArrayLike], t: int = 0
) -> bool | NDArray[np.bool_]:
    """Whether the signals satisfy the formula at ``t``: ``ρ > 0`` (batched like robustness)."""
    rho = robustness(formula, signals, t)
    return bool(rho > 0.0) if isinstance(rho, float) else rho > 0.0
