"""Tests of the STL language: parser, printer, canonical form, tokens and exact robustness."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.geometry import Region
from schemas.stl import (
    MAX_ATOMS,
    MAX_NESTING,
    PAPER_EXAMPLES,
    SUBSETS,
    TOKEN_VOCAB,
    Always,
    And,
    Atom,
    Eventually,
    Formula,
    Or,
    StlSyntaxError,
    StlToken,
    Temporal,
    canonical,
    classify_subset,
    formula_from_tokens,
    parse,
    predicate_signals,
    robustness,
    satisfies,
    structural_tokens,
    token_id,
)

REGIONS = ("A", "B", "C", "D")
H = 12  # horizon of generated formulas that are evaluated on signals


# ------------------------------------------------------------------------------------------
# Strategies


def _nary(children: st.SearchStrategy[Formula]) -> st.SearchStrategy[Formula]:
    return st.tuples(st.sampled_from([And, Or]), st.lists(children, min_size=2, max_size=3)).map(
        lambda t: t[0](tuple(t[1]))
    )


atoms = st.sampled_from(REGIONS).map(Atom)
chis = st.recursive(atoms, _nary, max_leaves=5)


def formulas(horizon: int) -> st.SearchStrategy[Formula]:
    intervals = st.tuples(st.integers(0, horizon), st.integers(0, horizon)).map(sorted)
    temporals = st.builds(
        lambda op, ab, c: op(ab[0], ab[1], c),
        st.sampled_from([Eventually, Always]),
        intervals,
        chis,
    )
    return st.recursive(st.one_of(temporals, temporals, atoms), _nary, max_leaves=6)


def _styled(f: Formula, data: st.DataObject, agent: str) -> str:
    """Print ``f`` with random operator spellings, whitespace and redundant parentheses."""
    ws = data.draw(st.sampled_from(["", " ", "  ", "\t"]))
    if isinstance(f, Atom):
        text = f"{agent} in {f.region}"
    elif isinstance(f, Temporal):
        words = ("F", "eventually", "Eventually") if f.op == "F" else ("G", "always", "ALWAYS")
        op = data.draw(st.sampled_from(words))
        text = f"{op}{ws}[{ws}{f.a}{ws},{ws}{f.b}{ws}]{ws}({_styled(f.child, data, agent)})"
    else:
        if isinstance(f, And):
            sep = data.draw(st.sampled_from([" and ", " AND ", " And ", "&", "&&", "∧", " & "]))
        else:
            sep = data.draw(st.sampled_from([" or ", " OR ", "|", "||", "∨", " | "]))
        parts = []
        for c in f.children:
            inner = _styled(c, data, agent)
            wrap = isinstance(c, Or) or data.draw(st.booleans())
            parts.append(f"({ws}{inner}{ws})" if wrap else inner)
        text = sep.join(parts)
    return f"({text})" if data.draw(st.booleans()) and data.draw(st.booleans()) else text


def _random_signals(seed: int, batch: int | None, length: int, discrete: bool) -> dict:
    rng = np.random.default_rng(seed)
    shape = (length,) if batch is None else (batch, length)
    if discrete:  # small integers: many exact zeros and ties
        return {r: rng.integers(-2, 3, size=shape).astype(np.float64) for r in REGIONS}
    return {r: rng.normal(size=shape) for r in REGIONS}


# ------------------------------------------------------------------------------------------
# Independent oracles, written directly from the semantics (one time step at a time)


def _holds(f: Formula, sig: dict, t: int, strict: bool) -> bool:
    if isinstance(f, Atom):
        v = float(sig[f.region][t])
        return v > 0 if strict else v >= 0
    if isinstance(f, And):
        return all(_holds(c, sig, t, strict) for c in f.children)
    if isinstance(f, Or):
        return any(_holds(c, sig, t, strict) for c in f.children)
    window = range(t + f.a, t + f.b + 1)
    if isinstance(f, Eventually):
        return any(_holds(f.child, sig, u, strict) for u in window)
    return all(_holds(f.child, sig, u, strict) for u in window)


def _rho(f: Formula, sig: dict, t: int) -> float:
    if isinstance(f, Atom):
        return float(sig[f.region][t])
    if isinstance(f, And):
        return min(_rho(c, sig, t) for c in f.children)
    if isinstance(f, Or):
        return max(_rho(c, sig, t) for c in f.children)
    values = [_rho(f.child, sig, u) for u in range(t + f.a, t + f.b + 1)]
    return max(values) if isinstance(f, Eventually) else min(values)


# ------------------------------------------------------------------------------------------
# Parser and printer


def test_paper_examples_parse_and_print() -> None:
    texts = [
        "F[11,15](agent in C)",
        "G[19,22](agent in B)",
        "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)",
        "(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)"
        " and F[32,77](agent in A)",
    ]
    assert [str(f) for f in PAPER_EXAMPLES] == texts
    f = parse("(F[18,28](v in C) or G[19,22](v in B)) and F[14,28](v in B) and F[32,77](v in A)")
    assert f == PAPER_EXAMPLES[3]
    assert f == And(
        (
            Or((Eventually(18, 28, Atom("C")), Always(19, 22, Atom("B")))),
            Eventually(14, 28, Atom("B")),
            Eventually(32, 77, Atom("A")),
        )
    )


@pytest.mark.parametrize(
    "text",
    [
        "F[1,2](agent in A) and G[3,4](agent in B)",
        "F[1,2](agent in A) AND G[3,4](agent in B)",
        "F[1,2](agent in A)&G[3,4](agent in B)",
        "F[1,2](agent in A) && G[3,4](agent in B)",
        "F[1,2](agent in A)∧G[3,4](agent in B)",
        "eventually[1,2](robot in A) and always[3,4](robot in B)",
        "F [ 1 , 2 ] ( v in A ) aNd G[3,4] v in B",
        "F[1,2](agent in A)and(G[3,4](agent in B))",
        "((F[1,2](agent in A))) and G[3,4](agent in B)",
    ],
)
def test_equivalent_spellings(text: str) -> None:
    assert parse(text) == And((Eventually(1, 2, Atom("A")), Always(3, 4, Atom("B"))))


def test_precedence_and_flattening() -> None:
    f = parse("agent in A or agent in B and agent in C or agent in D")
    assert f == Or((Atom("A"), And((Atom("B"), Atom("C"))), Atom("D")))
    assert parse("agent in A | agent in B || agent in C ∨ agent in D") == Or(
        tuple(Atom(r) for r in "ABCD")
    )
    # nested same-op nodes are flattened, by the parser and by the constructors
    assert parse("(agent in A and agent in B) and agent in C") == And(
        (Atom("A"), Atom("B"), Atom("C"))
    )
    assert And((And((Atom("A"), Atom("B"))), Atom("C"))).children == (
        Atom("A"),
        Atom("B"),
        Atom("C"),
    )
    assert (Atom("A") & Atom("B")) | Atom("C") == Or((And((Atom("A"), Atom("B"))), Atom("C")))
    assert str(parse("(agent in A or agent in B) and agent in C")) == (
        "(agent in A or agent in B) and agent in C"
    )
    assert str(parse("agent in A and agent in B or agent in C")) == (
        "agent in A and agent in B or agent in C"
    )


def test_bare_atom_and_custom_regions_and_horizon() -> None:
    assert parse("agent in A") == Atom("A")
    assert parse("v in Dock_2", regions=None) == Atom("Dock_2")
    assert parse("F[0,200](x in Z)", horizon=200, regions=["Z"]) == Eventually(0, 200, Atom("Z"))
    # region and agent names that look like operators are still names
    assert parse("F in G", regions=None) == Atom("G")
    assert str(parse("G[0,1](U in F)", regions=None)) == "G[0,1](agent in F)"
    with pytest.raises(ValueError, match="horizon"):
        parse("agent in A", horizon=-1)


@settings(max_examples=300, deadline=None)
@given(formulas(80))
def test_print_parse_round_trip(f: Formula) -> None:
    text = str(f)
    assert parse(text) == f
    assert str(parse(text)) == text


@settings(max_examples=200, deadline=None)
@given(formulas(80), st.data())
def test_parse_styled_text(f: Formula, data: st.DataObject) -> None:
    agent = data.draw(st.sampled_from(["agent", "v", "robot_1"]))
    assert parse(_styled(f, data, agent)) == f


MALFORMED = [
    # (text, offending substring (first occurrence) or None for end of input, message part)
    ("", None, "expected a formula"),
    ("   ", None, "found end of input"),
    ("F[11,15,3](agent in C)", ",3", "expected ']' after interval bound, found ','"),
    ("F[11 15](agent in C)", "15", "expected ',' after interval bound"),
    ("F[,15](agent in C)", ",", "expected integer lower bound, found ','"),
    ("F[1,](agent in C)", "]", "expected integer upper bound, found ']'"),
    ("F[1.5,3](agent in C)", "1.5", "interval bounds must be integers"),
    ("F[5,3](agent in C)", "5", "lower bound 5 exceeds upper bound 3"),
    ("F[-1,3](agent in C)", "-1", "lower bound -1 must be >= 0"),
    ("F[1,81](agent in C)", "81", "upper bound 81 exceeds the horizon 80"),
    ("F(agent in C)", "(", "expected '[' after 'F'"),
    ("F[1,2](G[3,4](agent in A))", "G", "nested"),
    ("F[1,2](agent in A and F[3,4](agent in B))", "F[3", "depth must be <= 1"),
    ("not agent in A", "not", "negation 'not'"),
    ("!F[1,2](agent in A)", "!", "negation"),
    ("~(agent in A)", "~", "negation"),
    ("F[1,2](¬agent in A)", "¬", "negation"),
    ("agent in A and NOT agent in B", "NOT", "negation"),
    ("agent in A -> F[1,2](agent in B)", "->", "implication '->'"),
    ("F[1,2](agent in A) => G[0,3](agent in B)", "=>", "implication"),
    ("agent in A implies agent in B", "implies", "implication"),
    ("F[0,5](agent in A) → G[1,2](agent in B)", "→", "implication"),
    ("agent in A <-> agent in B", "<->", "implication"),
    ("agent in A U[1,5] agent in B", "U", "Until"),
    ("(agent in A) until (agent in B)", "until", "Until"),
    ("(agent in A until agent in B)", "until", "Until"),
    ("U[1,5](agent in A)", "U", "Until"),
    ("agent in E", "E", "unknown region 'E' (expected one of A, B, C, D)"),
    ("agent A", "A", "expected 'in' after agent name 'agent', found identifier 'A'"),
    ("agent in", None, "expected a region name after 'in', found end of input"),
    ("agent in 3", "3", "expected a region name"),
    ("agent in and", "and", "expected a region name after 'in', found 'and'"),
    ("(agent in A", None, "expected ')' to close '(' at position 0"),
    ("F[1,2](agent in A", None, "expected ')' to close '(' at position 6"),
    ("agent in A)", ")", "expected 'and', 'or' or end of input, found ')'"),
    ("agent in A and", None, "expected a formula"),
    ("and agent in A", "and", "expected a formula"),
    ("agent in A or or agent in B", "or agent", "found 'or'"),
    ("F[1,2](agent in A) G[1,2](agent in B)", "G", "expected 'and', 'or' or end of input"),
    ("X[1,2](agent in A)", "X", "unknown temporal operator 'X'"),
    ("f[1,2](agent in A)", "f", "unknown temporal operator 'f'"),
    ("agent in A $ agent in B", "$", "unexpected character '$'"),
    ("F[1,2]()", ")", "expected a formula"),
    ("F[1,2]", None, "expected a formula"),
    ("in A", "in", "expected an agent name before 'in'"),
    ("always(agent in A)", "(", "expected '[' after 'always'"),
]


def test_enough_malformed_cases() -> None:
    assert len(MALFORMED) >= 25


@pytest.mark.parametrize(("text", "marker", "message"), MALFORMED)
def test_malformed_formulas(text: str, marker: str | None, message: str) -> None:
    expected = len(text) if marker is None else text.index(marker)
    with pytest.raises(StlSyntaxError) as info:
        parse(text)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.position == expected
    assert message in str(err)
    assert str(err).startswith(f"position {expected}: ")
    assert "\n" not in str(err)


DEEP = "(" * 330 + "agent in A" + ")" * 330

# Inputs past the parser's limits: (text, keyword arguments, position, message). Each once
# escaped as another error type or was accepted.
LIMITS = [
    (DEEP, {}, MAX_NESTING, "nests deeper than 64 levels"),  # once RecursionError
    ("F[0," + "9" * 5000 + "](agent in A)", {}, 4, "upper bound has 5000 digits"),  # ValueError
    ("F[" + "1" * 10 + ",20](agent in A)", {}, 2, "lower bound has 10 digits"),
    ("F[0,\u0663](agent in A)", {}, 4, "unexpected character '\u0663'"),  # Arabic-Indic 3
    ("F[0,\uff11\uff15](agent in A)", {}, 4, "unexpected character"),  # fullwidth 15
    ("F[\u06f1,5](agent in A)", {}, 2, "unexpected character"),  # Persian 1
    ("F[0,5](agent in \u00b2)", {"regions": None}, 16, "is not an identifier"),  # ValueError
    (" and ".join(["agent in A"] * (MAX_ATOMS + 1)), {}, 15 * MAX_ATOMS, "more than 256 atoms"),
    ("agent in A" + " " * 20_000, {}, 16384, "longer than 16384 characters"),
]


@pytest.mark.parametrize(("text", "kwargs", "position", "message"), LIMITS)
def test_limits_are_syntax_errors_with_a_position(
    text: str, kwargs: dict, position: int, message: str
) -> None:
    with pytest.raises(StlSyntaxError) as info:
        parse(text, **kwargs)
    assert info.value.position == position
    assert message in info.value.reason


def test_the_limits_themselves_are_accepted() -> None:
    nested = "(" * MAX_NESTING + "agent in A" + ")" * MAX_NESTING
    assert parse(nested) == Atom("A")
    assert parse("F[0,000000080](agent in A)") == Eventually(0, 80, Atom("A"))
    atoms = " or ".join(f"agent in {r}" for r in ["A", "B", "C", "D"] * (MAX_ATOMS // 4))
    assert len(parse(atoms).children) == MAX_ATOMS  # type: ignore[attr-defined]
    assert parse("F[0,5](agent in Zone_1)", regions=None) == Eventually(0, 5, Atom("Zone_1"))


def test_a_deep_formula_is_refused_inside_temporal_operators_too() -> None:
    text = "F[0,5](" + "(" * 200 + "agent in A" + ")" * 200 + ")"
    with pytest.raises(StlSyntaxError, match="nests deeper"):
        parse(text)


def test_parse_rejects_non_text_and_bad_regions() -> None:
    with pytest.raises(TypeError):
        parse(42)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="identifiers"):
        parse("agent in A", regions=["A", "not a name"])


# ------------------------------------------------------------------------------------------
# AST construction, properties and canonical form


def test_constructors_validate() -> None:
    with pytest.raises(ValueError, match="nested"):
        Eventually(0, 3, Always(1, 2, Atom("A")))
    with pytest.raises(ValueError, match="nested"):
        Always(0, 3, And((Atom("B"), Eventually(1, 2, Atom("A")))))
    with pytest.raises(ValueError, match="0 <= a <= b"):
        Eventually(4, 3, Atom("A"))
    with pytest.raises(ValueError, match="0 <= a <= b"):
        Always(-1, 3, Atom("A"))
    with pytest.raises(TypeError, match="integers"):
        Eventually(1.5, 3, Atom("A"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least 2"):
        And((Atom("A"),))
    with pytest.raises(TypeError, match="formulas"):
        Or((Atom("A"), "agent in B"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="identifier"):
        Atom("not an id")
    # F inside an and at the top level is fine: depth is still 1
    assert And((Eventually(1, 2, Atom("A")), Always(3, 4, Atom("B")))).horizon == 4


def test_horizon_and_regions() -> None:
    f = PAPER_EXAMPLES[3]
    assert f.horizon == 77
    assert f.regions == ("A", "B", "C")
    assert Atom("D").horizon == 0
    assert parse("agent in B or G[2,9](agent in A)").horizon == 9
    for node in f.walk():
        assert isinstance(node.horizon, int)
        assert list(node.regions) == sorted(set(node.regions))


def test_canonical_examples() -> None:
    f = parse("F[3,4](agent in B) and (G[1,2](agent in A) or F[0,9](agent in C)) and agent in A")
    g = parse("agent in A and (F[0,9](agent in C) or G[1,2](agent in A)) and F[3,4](agent in B)")
    assert f != g
    assert canonical(f) == canonical(g)
    assert str(canonical(f)) == (
        "(F[0,9](agent in C) or G[1,2](agent in A)) and F[3,4](agent in B) and agent in A"
    )
    # duplicates collapse, and a collapsed operand merges into its parent
    h = parse("(agent in A and agent in A) or (agent in B or agent in C)")
    assert canonical(h) == Or((Atom("A"), Atom("B"), Atom("C")))
    assert canonical(parse("F[1,2](agent in C or agent in C)")) == Eventually(1, 2, Atom("C"))
    w = parse("(agent in A or agent in B) and (agent in B or agent in A) or agent in C")
    assert canonical(w) == Or((Atom("A"), Atom("B"), Atom("C")))


def _shuffled(f: Formula, rng: np.random.Generator) -> Formula:
    """An equivalent formula up to commutation and duplication of and/or operands."""
    if isinstance(f, Atom):
        return f
    if isinstance(f, Temporal):
        return type(f)(f.a, f.b, _shuffled(f.child, rng))
    kids = [_shuffled(c, rng) for c in f.children]
    if rng.random() < 0.3:
        kids.append(kids[int(rng.integers(len(kids)))])
    order = rng.permutation(len(kids))
    return type(f)(tuple(kids[i] for i in order))


@settings(max_examples=300, deadline=None)
@given(formulas(80), st.integers(0, 2**32 - 1))
def test_canonical_idempotent_and_commutation_invariant(f: Formula, seed: int) -> None:
    c = canonical(f)
    assert canonical(c) == c
    assert parse(str(c)) == c
    g = _shuffled(f, np.random.default_rng(seed))
    assert canonical(g) == c
    assert str(canonical(g)) == str(c)
    assert c.regions == f.regions
    assert c.horizon == f.horizon


# ------------------------------------------------------------------------------------------
# Subsets and structural tokens


@pytest.mark.parametrize(
    ("text", "subset"),
    [
        ("F[11,15](agent in C)", "single-F"),
        ("G[19,22](agent in B)", "single-G"),
        ("F[1,5](agent in A) and G[6,9](agent in B)", "only-AND"),
        ("F[1,5](agent in A) or G[6,9](agent in B) or F[0,3](agent in C)", "only-OR"),
        ("(F[18,28](agent in C) or G[19,22](agent in B)) and F[14,28](agent in B)", "and-or"),
        ("F[1,2](agent in A and agent in B)", "only-AND"),  # and/or count inside χ too
        ("G[1,2](agent in A or agent in B)", "only-OR"),
        ("F[1,2](agent in A or agent in B and agent in C)", "and-or"),
        ("agent in A and F[1,2](agent in B)", "only-AND"),
    ],
)
def test_classify_subset(text: str, subset: str) -> None:
    assert classify_subset(parse(text)) == subset
    assert subset in SUBSETS


def test_classify_subset_of_bare_atom_is_an_error() -> None:
    with pytest.raises(ValueError, match="no subset"):
        classify_subset(Atom("A"))


@settings(max_examples=200, deadline=None)
@given(formulas(80))
def test_every_temporal_formula_has_a_subset(f: Formula) -> None:
    if f.is_temporal_free and isinstance(f, Atom):
        return
    subset = classify_subset(f)
    assert subset in SUBSETS
    single = not any(isinstance(n, (And, Or)) for n in f.walk())
    assert subset.startswith("single-") == single


def test_structural_tokens_of_paper_formula() -> None:
    toks = structural_tokens(PAPER_EXAMPLES[2])
    assert toks == [
        StlToken("and", 0, 0, "", 0, 2),
        StlToken("or", 0, 0, "", 1, 2),
        StlToken("F", 18, 28, "", 2, 1),
        StlToken("atom", 0, 0, "C", 3, 0),
        StlToken("G", 19, 22, "", 2, 1),
        StlToken("atom", 0, 0, "B", 3, 0),
        StlToken("F", 14, 28, "", 1, 1),
        StlToken("atom", 0, 0, "B", 2, 0),
    ]
    ids = [token_id(t) for t in toks]
    assert ids == [TOKEN_VOCAB[k] for k in ("and", "or", "F", "C", "G", "B", "F", "B")]
    assert len(set(TOKEN_VOCAB.values())) == len(TOKEN_VOCAB)
    assert TOKEN_VOCAB["<pad>"] == 0
    with pytest.raises(ValueError, match="vocabulary"):
        token_id(StlToken("atom", 0, 0, "Z", 0, 0))
    with pytest.raises(ValueError):
        StlToken("until", 0, 0, "", 0, 2)


@settings(max_examples=200, deadline=None)
@given(formulas(80))
def test_tokens_round_trip(f: Formula) -> None:
    toks = structural_tokens(f)
    assert formula_from_tokens(toks) == f
    assert toks[0].depth == 0
    assert sum(t.arity for t in toks) == len(toks) - 1
    assert [t.region for t in toks if t.op == "atom"] == [
        n.region for n in f.walk() if isinstance(n, Atom)
    ]


def test_formula_from_bad_tokens() -> None:
    toks = structural_tokens(PAPER_EXAMPLES[2])
    with pytest.raises(ValueError, match="ends early"):
        formula_from_tokens(toks[:-1])
    with pytest.raises(ValueError, match="left over"):
        formula_from_tokens(toks + toks[-1:])
    with pytest.raises(ValueError, match="depth"):
        formula_from_tokens([toks[0], *toks[1:3], StlToken("atom", 0, 0, "C", 5, 0), *toks[4:]])


# ------------------------------------------------------------------------------------------
# Predicate signals


def test_predicate_signals_follow_design_formulas() -> None:
    rng = np.random.default_rng(7)
    pts = rng.uniform(-6, 6, size=(400, 2))
    rect = Region.rect("B", (1.0, -0.5), (3.0, 2.0))
    circle = Region.circle("A", (-1.0, 2.0), 1.5)
    sig = predicate_signals(pts, {"A": circle, "B": rect})
    x, y = pts[:, 0], pts[:, 1]
    x0, x1, y0, y1 = -0.5, 2.5, -1.5, 0.5
    inside = np.minimum.reduce([x - x0, x1 - x, y - y0, y1 - y])
    outside = -np.hypot(
        np.maximum.reduce([x0 - x, 0 * x, x - x1]), np.maximum.reduce([y0 - y, 0 * y, y - y1])
    )
    np.testing.assert_allclose(sig["B"], np.where(inside >= 0, inside, outside), atol=1e-12)
    np.testing.assert_allclose(sig["A"], 1.5 - np.hypot(x + 1.0, y - 2.0), atol=1e-12)
    assert set(sig) == {"A", "B"} and sig["A"].shape == (400,)


def _winding_inside(p: np.ndarray, verts: np.ndarray) -> np.ndarray:
    d = verts[None, :, :] - p[:, None, :]
    ang = np.arctan2(d[..., 1], d[..., 0])
    turn = np.diff(np.concatenate([ang, ang[:, :1]], axis=1), axis=1)
    turn = (turn + np.pi) % (2 * np.pi) - np.pi
    return np.abs(turn.sum(axis=1)) > np.pi


def test_predicate_signals_polygon_matches_brute_force() -> None:
    verts = np.array([(0, 0), (4, 0), (4, 1), (1, 1), (1, 3), (0, 3)], dtype=float)  # an L
    poly = Region.polygon("D", verts)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1.5, 5.0, size=(500, 2))
    sig = predicate_signals(pts, [poly])["D"]
    # brute force: distance to densely sampled boundary, sign from the winding number
    s = np.linspace(0.0, 1.0, 2001)[:, None, None]
    boundary = (verts[None] + s * (np.roll(verts, -1, axis=0) - verts)[None]).reshape(-1, 2)
    dist = np.linalg.norm(pts[:, None, :] - boundary[None], axis=-1).min(axis=1)
    expected = np.where(_winding_inside(pts, verts), dist, -dist)
    np.testing.assert_allclose(sig, expected, atol=2e-3)


def test_predicate_signals_shapes_and_errors() -> None:
    regs = [Region.circle("A", (0, 0), 1.0), Region.rect("B", (3, 0), (1, 1))]
    rng = np.random.default_rng(0)
    traj = rng.normal(size=(3, 9, 3))
    batched = predicate_signals(traj, regs)
    assert batched["A"].shape == (3, 9)
    for i in range(3):
        single = predicate_signals(traj[i], regs)
        np.testing.assert_array_equal(single["B"], batched["B"][i])
    np.testing.assert_array_equal(predicate_signals(traj[..., :2], regs)["A"], batched["A"])
    with pytest.raises(ValueError, match="shape"):
        predicate_signals(np.zeros((9, 4)), regs)
    with pytest.raises(ValueError, match="finite"):
        predicate_signals(np.full((9, 2), np.nan), regs)
    with pytest.raises(ValueError, match="differs"):
        predicate_signals(traj, {"C": regs[0]})
    with pytest.raises(ValueError, match="twice"):
        predicate_signals(traj, [regs[0], regs[0]])


# ------------------------------------------------------------------------------------------
# Exact robustness


def test_robustness_by_hand() -> None:
    a = np.array([-1.0, -0.5, 0.3, 0.2, -2.0, 0.1])
    b = np.array([0.4, 0.6, 0.5, -0.1, 0.9, 0.9])
    sig = {"A": a, "B": b}
    assert robustness(parse("F[1,3](agent in A)"), sig) == 0.3
    assert robustness(parse("G[0,2](agent in B)"), sig) == 0.4
    assert robustness(parse("G[0,3](agent in B)"), sig) == -0.1
    assert robustness(parse("agent in A"), sig) == -1.0
    assert robustness(parse("F[0,5](agent in A and agent in B)"), sig) == 0.3
    assert robustness(parse("F[1,3](agent in A) and G[0,2](agent in B)"), sig) == 0.3
    assert robustness(parse("F[4,4](agent in A) or G[4,5](agent in B)"), sig) == 0.9
    assert robustness(parse("F[1,3](agent in A)"), sig, t=2) == 0.2  # window [3, 5]
    assert satisfies(parse("F[1,3](agent in A)"), sig) is True
    assert satisfies(parse("G[0,3](agent in B)"), sig) is False
    assert isinstance(robustness(parse("F[1,3](agent in A)"), sig), float)


@settings(max_examples=300, deadline=None)
@given(formulas(H), st.integers(0, 2**32 - 1), st.booleans(), st.integers(0, 3))
def test_sign_agrees_with_boolean_semantics(f: Formula, seed: int, discrete: bool, t: int) -> None:
    sig = _random_signals(seed, None, H + 4, discrete)
    rho = robustness(f, sig, t=t)
    assert (rho > 0) == _holds(f, sig, t, strict=True)
    assert (rho >= 0) == _holds(f, sig, t, strict=False)
    assert satisfies(f, sig, t=t) == (rho > 0)


@settings(max_examples=300, deadline=None)
@given(formulas(H), st.integers(0, 2**32 - 1), st.booleans(), st.integers(0, 3))
def test_exact_matches_reference_monitor(f: Formula, seed: int, discrete: bool, t: int) -> None:
    sig = _random_signals(seed, None, H + 4, discrete)
    assert robustness(f, sig, t=t) == _rho(f, sig, t)


@settings(max_examples=150, deadline=None)
@given(formulas(H), st.integers(0, 2**32 - 1), st.booleans())
def test_batched_equals_one_by_one(f: Formula, seed: int, discrete: bool) -> None:
    sig = _random_signals(seed, 7, H + 1, discrete)
    rho = robustness(f, sig)
    assert isinstance(rho, np.ndarray) and rho.shape == (7,) and rho.dtype == np.float64
    for i in range(7):
        assert rho[i] == robustness(f, {r: s[i] for r, s in sig.items()})
    np.testing.assert_array_equal(satisfies(f, sig), rho > 0)


def test_robustness_of_trajectory_through_regions() -> None:
    regs = [Region.circle("A", (0.0, 0.0), 1.0), Region.rect("B", (5.0, 0.0), (2.0, 2.0))]
    traj = np.stack([np.linspace(0.0, 5.0, 11), np.zeros(11)], axis=1)  # A at t=0, B at t=10
    sig = predicate_signals(traj, regs)
    assert robustness(parse("F[8,10](agent in B)"), sig) == pytest.approx(1.0)
    assert robustness(parse("G[0,1](agent in A)"), sig) == pytest.approx(0.5)
    assert robustness(parse("F[0,3](agent in B)"), sig) == pytest.approx(-(4.0 - 1.5))
    assert not satisfies(parse("G[0,2](agent in A)"), sig)


def test_robustness_input_errors() -> None:
    f = PAPER_EXAMPLES[3]
    sig = {r: np.zeros(81) for r in REGIONS}
    assert robustness(f, sig) == 0.0
    with pytest.raises(ValueError, match="length >= 78"):
        robustness(f, {r: np.zeros(77) for r in REGIONS})
    with pytest.raises(ValueError, match="length >= 83"):
        robustness(f, sig, t=5)
    with pytest.raises(ValueError, match="no signal for region 'A'"):
        robustness(f, {"B": np.zeros(81), "C": np.zeros(81)})
    with pytest.raises(ValueError, match="shape"):
        robustness(f, {"A": np.zeros(81), "B": np.zeros((2, 81)), "C": np.zeros(81)})
    with pytest.raises(ValueError, match="t must be"):
        robustness(f, sig, t=-1)
    with pytest.raises(TypeError):
        robustness("F[1,2](agent in A)", sig)  # type: ignore[arg-type]
    assert math.isnan(robustness(parse("agent in A"), {"A": np.array([np.nan])}))
