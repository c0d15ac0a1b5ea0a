"""Property-based tests (hypothesis) of the readers and of graph building."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from nrio.data.errors import DataFormatError
from nrio.data.folder import read_sequence_report, write_sequence
from nrio.data.sequence import Sequence
from nrio.graphs.builder import ANCHOR_TO_TAG, TAG_TO_BODY, anchors_per_item, build_graphs

SETTINGS = settings(
    max_examples=int(os.environ.get("NRIO_HYPOTHESIS_EXAMPLES", 40)),
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
ID = st.text(alphabet="abcXYZ019_-", min_size=1, max_size=4)


@st.composite
def sequences(draw) -> Sequence:
    T = draw(st.integers(1, 12))
    M = draw(st.integers(1, 3))
    A = draw(st.integers(1, 6))
    anchor_ids = draw(st.lists(ID, min_size=A, max_size=A, unique=True))
    tag_ids = draw(st.lists(ID, min_size=M, max_size=M, unique=True))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    t = np.round(np.cumsum(rng.uniform(0.001, 1.0, T)), 6)
    assume(np.all(np.diff(t) > 0))
    mask = rng.random((T, M, A)) < draw(st.floats(0.05, 1.0))
    mask[:, 0, 0] |= ~mask.any(axis=(1, 2))  # every step has a range (a step is its rows)
    ranges = np.round(rng.uniform(0.001, 999.0, (T, M, A)), 6)
    kw = {}
    if draw(st.booleans()):
        kw["gt_t"] = np.concatenate([[t[0] - 0.5], t, [t[-1] + 0.5]])
        q = rng.normal(size=(T + 2, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        kw["gt"] = np.concatenate([rng.normal(size=(T + 2, 3)), q], axis=1)
    if draw(st.booleans()):
        n = draw(st.integers(1, 30))
        kw["imu_t"] = np.round(np.sort(rng.uniform(-1, t[-1] + 1, n)), 6)
        assume(np.all(np.diff(kw["imu_t"]) > 0))
        kw["imu"] = rng.normal(size=(n, 6))
    return Sequence(
        "p",
        anchor_ids,
        np.round(rng.normal(size=(A, 3)) * 5, 6),
        tag_ids,
        np.round(rng.normal(size=(M, 3)) * 0.2, 6),
        t,
        ranges,
        mask,
        **kw,
    )


@SETTINGS
@given(seq=sequences(), compress=st.booleans())
def test_any_valid_sequence_round_trips(seq, compress):
    with tempfile.TemporaryDirectory() as d:
        write_sequence(seq, Path(d) / "s", compress=compress)
        back, report = read_sequence_report(Path(d) / "s", cache=False)
    assert back.anchor_ids == seq.anchor_ids and back.tag_ids == seq.tag_ids
    for k in ("t", "ranges", "mask", "anchors_w", "tags_b", "imu_t", "imu", "gt_t"):
        a, b = getattr(seq, k), getattr(back, k)
        assert (a is None) == (b is None), k
        if a is not None:
            np.testing.assert_array_equal(a, b, err_msg=k)
    if seq.gt is not None:
        np.testing.assert_allclose(back.gt, seq.gt, atol=1e-12)
    assert report.measurements == seq.mask.sum() and report.num_dropped == 0


TOKENS = ["", "nan", "inf", "-inf", "-1", "0", "1e9", "abc", "ghost", "1,2", " ", "0.5", "1e-300"]


@SETTINGS
@given(
    seq=sequences(),
    edits=st.lists(
        st.tuples(st.integers(0, 10_000), st.integers(0, 3), st.sampled_from(TOKENS)),
        min_size=1,
        max_size=4,
    ),
    stem=st.sampled_from(["ranges", "anchors", "tags", "imu", "groundtruth"]),
    mode=st.sampled_from(["error", "drop"]),
)
def test_corrupted_files_give_a_located_error_or_clean_data(seq, edits, stem, mode):
    """Any corruption: a DataFormatError naming the file (and a line inside it), or a sequence
    whose valid ranges are finite and positive. Never another exception, never NaN."""
    with tempfile.TemporaryDirectory() as d:
        sdir = write_sequence(seq, Path(d) / "s")
        p = sdir / f"{stem}.csv"
        if not p.is_file():
            return
        lines = p.read_text().splitlines()
        for row, col, token in edits:
            i = 1 + row % (len(lines) - 1)  # never the header
            fields = lines[i].split(",")
            fields[col % len(fields)] = token
            lines[i] = ",".join(fields)
        p.write_text("\n".join(lines) + "\n")
        try:
            back, report = read_sequence_report(sdir, cache=False, on_invalid=mode)
        except DataFormatError as e:
            assert Path(e.path).parent == sdir  # the error may name another file (an id
            if e.line is not None:  # edited in tags.csv is then unknown in ranges.csv)
                assert 1 <= e.line <= len(Path(e.path).read_text().splitlines())
            return
    assert np.isfinite(back.ranges).all() and (back.ranges[back.mask] > 0).all()
    assert (back.ranges[back.mask] <= 1000).all() and (np.diff(back.t) > 0).all()
    for k in ("anchors_w", "tags_b", "imu", "gt"):
        v = getattr(back, k)
        assert v is None or np.isfinite(v).all()
    assert report.measurements == back.mask.sum()


# ------------------------------------------------------------------------ graph building
@st.composite
def graph_inputs(draw):
    B = draw(st.integers(1, 5))
    M = draw(st.integers(1, 4))
    A = draw(st.integers(0, 9))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    mask = torch.rand(B, M, A, generator=g) < draw(st.floats(0.0, 1.0))
    tag_valid = torch.rand(B, M, generator=g) < 0.8
    ranges = torch.rand(B, M, A, generator=g) * 20
    ranges = torch.where(mask, ranges, torch.full_like(ranges, float("nan")))  # junk behind mask
    return {
        "anchors_n": torch.randn(B, A, 3, generator=g),
        "ranges": ranges,
        "mask": mask,
        "tags_b": torch.randn(B, M, 3, generator=g),
        "tag_valid": tag_valid,
        "body_x": torch.randn(B, 5, generator=g),
    }


@settings(max_examples=100, deadline=None, database=None)
@given(x=graph_inputs())
def test_graphs_have_one_anchor_node_per_valid_measurement(x):
    g = build_graphs(**x)
    valid = x["mask"] & x["tag_valid"][:, :, None]
    B = x["mask"].shape[0]
    assert g["anchor"].x.shape[0] == int(valid.sum())
    assert g["tag"].x.shape[0] == int(x["tag_valid"].sum()) and g["body"].x.shape[0] == B
    assert torch.isfinite(g["anchor"].x).all()  # what lies behind the mask never gets in
    assert torch.equal(anchors_per_item(g), valid.flatten(1).sum(-1))
    a2t = g[ANCHOR_TO_TAG].edge_index
    assert torch.equal(g["anchor"].batch[a2t[0]], g["tag"].batch[a2t[1]])
    t2b = g[TAG_TO_BODY].edge_index
    assert torch.equal(g["tag"].batch[t2b[0]], t2b[1])
    if a2t.numel():
        assert int(a2t[1].max()) < g["tag"].x.shape[0]
