"""Offline RRT* tree generation (thesis §8.3): validity, forest structure, storage.

Most tests use a synthetic validity model (an ellipsoidal stable set with a critical
shell and an unstable hole in 18-D) so they do not depend on the stability model; one
small real build runs once ``common.stability`` exists.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math

import numpy as np
import pytest

pytest.importorskip("ompl")

from common.kinematics import nominal_joints, tips_in_body  # noqa: E402
from common.model import load_model  # noqa: E402
from services.stabiliser import trees as tr  # noqa: E402
from services.stabiliser import trees_cli  # noqa: E402

MODEL = load_model("phantomx")
SCALE = np.linspace(0.6, 1.4, 18)
PARAMS = tr.TreeParams(nodes=240, roots=2, explore_chains=16, explore_steps=40)
INCLINATIONS = [(0.0, 0.0), (0.0, math.radians(10.0))]


def synthetic(model=MODEL):
    """(roll, pitch) → codes_fn: stable inside an ellipsoid around c_init, critical in a
    shell, unstable outside and in a small hole (a non-convex set)."""

    def factory(roll: float, pitch: float):
        c = tr.c_init(model, roll, pitch)
        hole = c + 0.25 * np.eye(18)[4]

        def codes(joints: np.ndarray) -> np.ndarray:
            j = np.asarray(joints, dtype=float)
            r = np.linalg.norm((j - c) / SCALE, axis=-1)
            out = np.where(r < 0.4, 0, np.where(r < 0.5, 1, 2))
            out[np.linalg.norm(j - hole, axis=-1) < 0.08] = 2
            return out.astype(np.int8)

        return codes

    return factory


@pytest.fixture(scope="module")
def forest() -> tr.TreeSet:
    return tr.build_trees(MODEL, synthetic(), INCLINATIONS, PARAMS, seed=7, progress=False,
                         validity_name="synthetic")


def test_every_node_and_edge_is_valid(forest: tr.TreeSet) -> None:
    factory = synthetic()
    node_incl = forest.node_inclination()
    for k, (roll, pitch) in enumerate(forest.inclinations):
        codes = factory(roll, pitch)
        sel = np.flatnonzero(node_incl == k)
        assert np.all(codes(forest.nodes[sel]) <= tr.CRITICAL)
        for i in sel:
            p = forest.parent[i]
            if p >= 0:
                edge = tr.interpolate_edge(forest.nodes[p], forest.nodes[i], PARAMS.resolution)
                assert np.all(codes(edge) <= tr.CRITICAL), f"edge {p} -> {i} leaves C_S"
                # RRT* never extends further than its range (§7.1 growth factor)
                assert np.linalg.norm(forest.nodes[i] - forest.nodes[p]) <= PARAMS.range + 1e-9
        # roots are stable (C_R, §8.2), goals critical (eq. 8.1)
        trees = np.flatnonzero(forest.tree_inclination == k)
        assert np.all(codes(forest.nodes[forest.roots[trees]]) == tr.STABLE)
        assert np.all(codes(forest.goals[trees]) == tr.CRITICAL)


def test_parents_form_a_forest_rooted_at_the_roots(forest: tr.TreeSet) -> None:
    tr.check_structure(forest)
    m = len(forest)
    assert forest.n_trees == PARAMS.roots * len(INCLINATIONS)
    assert np.array_equal(np.flatnonzero(forest.parent < 0), forest.roots)
    for node in range(0, m, 37):
        path = forest.path_to_root(node)
        assert path[0] == node
        assert path[-1] == forest.roots[forest.tree[node]]
        assert np.all(forest.tree[path] == forest.tree[node])
        states = forest.path_states(node)
        length = np.sum(np.linalg.norm(np.diff(states, axis=0), axis=1))
        assert forest.cost[node] == pytest.approx(length, abs=1e-9)
    # at least `nodes` nodes per inclination (§8.4.1)
    for k in range(len(INCLINATIONS)):
        assert forest.nodes_of(k).size >= PARAMS.nodes


def test_nodes_lie_in_the_planning_box_not_the_joint_range(forest: tr.TreeSet) -> None:
    lim = np.array(MODEL.joint_limits)
    node_incl = forest.node_inclination()
    for k in range(len(INCLINATIONS)):
        pts = forest.nodes[node_incl == k]
        assert np.all(pts >= forest.bounds_low[k] - 1e-12)
        assert np.all(pts <= forest.bounds_high[k] + 1e-12)
        width = forest.bounds_high[k] - forest.bounds_low[k]
        assert np.all(width < 0.5 * (lim[:, 1] - lim[:, 0]))
        # the box holds the synthetic stable set's extent along every joint (up to the limits)
        assert np.all(forest.bounds_low[k] <= np.maximum(forest.c_init[k] - 0.3 * SCALE,
                                                         lim[:, 0]))
        assert np.all(forest.bounds_high[k] >= np.minimum(forest.c_init[k] + 0.3 * SCALE,
                                                          lim[:, 1]))


def test_c_init_puts_the_feet_on_the_inclined_plane_with_the_body_level() -> None:
    assert np.allclose(tr.c_init(MODEL), nominal_joints(MODEL))
    nominal = np.array(MODEL.nominal_tips)
    for roll, pitch in [(0.0, math.radians(-20)), (0.0, math.radians(15)),
                        (math.radians(10), math.radians(5))]:
        tips = tips_in_body(MODEL, tr.c_init(MODEL, roll, pitch))
        assert np.allclose(tips[:, :2], nominal[:, :2], atol=1e-9)
        n = tr.inclination_matrix(roll, pitch)[:, 2]
        below = np.array([0.0, 0.0, nominal[0, 2]])
        assert np.allclose((tips - below) @ n, 0.0, atol=1e-9)  # on the plane


def test_round_trip_through_the_file(forest: tr.TreeSet, tmp_path) -> None:
    path = tr.save(forest, tmp_path / "trees.npz")
    back = tr.load(path, MODEL)
    for name in tr._ARRAYS:
        assert np.array_equal(getattr(back, name), getattr(forest, name)), name
    assert back.meta == forest.meta
    assert back.meta["geometry_hash"] == MODEL.geometry_hash()
    assert back.meta["inclinations_deg"] == [[0.0, 0.0], [0.0, 10.0]]


def test_a_file_for_another_model_or_constraint_set_is_refused(forest, tmp_path) -> None:
    path = tr.save(forest, tmp_path / "trees.npz")
    with pytest.raises(tr.TreeFileError, match="another model.*robot 'phantomx'"):
        tr.load(path, load_model("phantomx_long"))
    tighter = dataclasses.replace(
        MODEL, constraints=dataclasses.replace(MODEL.constraints, tip_box=(0.07, 0.04, 0.1)))
    with pytest.raises(tr.TreeFileError, match="constraints hash"):
        tr.load(path, tighter)
    moved = dataclasses.replace(MODEL, links=dataclasses.replace(MODEL.links, tibia=0.15))
    with pytest.raises(tr.TreeFileError, match="geometry hash"):
        tr.load(path, moved)


def test_corrupt_files_are_refused(forest: tr.TreeSet, tmp_path) -> None:
    path = tr.save(forest, tmp_path / "trees.npz")
    raw = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(tr.TreeFileError, match="corrupt|unreadable"):
        tr.load(tmp_path / "cut.npz", MODEL)
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(tr.TreeFileError, match="not a tree file"):
        tr.load(tmp_path / "other.npz")
    with pytest.raises(tr.TreeFileError, match="no such"):
        tr.load(tmp_path / "missing.npz")

    def tampered(**changes) -> tr.TreeSet:
        fields = {f.name: getattr(forest, f.name) for f in dataclasses.fields(forest)}
        fields.update(changes)
        return tr.TreeSet(**fields)

    cyc = forest.parent.copy()
    cyc[5] = 7  # a parent after its child
    bad_nodes = forest.nodes.copy()
    bad_nodes[3, 2] = np.nan
    for name, broken in [
        ("parent", tampered(parent=cyc)),
        ("nodes", tampered(nodes=bad_nodes)),
        ("cost", tampered(cost=forest.cost * 1.01 + 1e-3)),
        ("roots", tampered(roots=forest.roots[:-1],
                           goals=forest.goals[:-1], goal_reached=forest.goal_reached[:-1],
                           tree_inclination=forest.tree_inclination[:-1])),
    ]:
        p = tr.save(broken, tmp_path / f"{name}.npz")
        with pytest.raises(tr.TreeFileError, match="corrupt tree file"):
            tr.load(p, MODEL)


def test_deterministic_for_a_seed(forest: tr.TreeSet) -> None:
    again = tr.build_trees(MODEL, synthetic(), INCLINATIONS, PARAMS, seed=7, progress=False,
                          validity_name="synthetic")
    assert np.array_equal(again.nodes, forest.nodes)
    assert np.array_equal(again.parent, forest.parent)
    other = tr.build_trees(MODEL, synthetic(), INCLINATIONS[:1], PARAMS, seed=8,
                          progress=False)
    assert not np.array_equal(other.nodes[: len(other) // 2],
                              forest.nodes[: len(other) // 2])


def test_progress_bar_writes_to_the_given_stream() -> None:
    import io

    buf = io.StringIO()
    bar = tr.Progress(100, stream=buf)
    for i in range(0, 101, 5):
        bar.update(i, "tree 1/1")
    bar.close()
    lines = buf.getvalue().splitlines()
    assert 5 <= len(lines) <= 11  # not a terminal: one line per 10 %
    assert lines[-1].startswith("[" + "#" * 30 + "] 100.0% 100/100")


def test_cli_info_and_errors(forest: tr.TreeSet, tmp_path, capsys) -> None:
    path = tr.save(forest, tmp_path / "trees.npz")
    assert trees_cli.main(["info", str(path), "--robot", "phantomx"]) == 0
    out = capsys.readouterr().out
    assert "phantomx" in out and MODEL.geometry_hash() in out and "10.0" in out
    assert trees_cli.main(["info", str(path), "--robot", "phantomx_long"]) == 1
    assert "another model" in capsys.readouterr().err
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    assert trees_cli.main(["info", str(tmp_path / "junk.npz")]) == 1
    assert "corrupt" in capsys.readouterr().err


def test_inclination_specs() -> None:
    assert trees_cli.parse_degrees("-20:20:5") == [-20, -15, -10, -5, 0, 5, 10, 15, 20]
    assert trees_cli.parse_degrees("0,5,-5") == [0, 5, -5]
    assert trees_cli.parse_degrees("3") == [3]
    for bad in ("a:b", "5:0:1", "0:10:0", "90", ""):
        with pytest.raises(Exception, match="inclination"):
            trees_cli.parse_degrees(bad)


def test_default_path_honours_hexapod_data(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("HEXAPOD_DATA", str(tmp_path))
    assert tr.default_tree_path("phantomx") == tmp_path / "trees" / "phantomx.npz"
    monkeypatch.delenv("HEXAPOD_DATA")
    assert tr.default_tree_path("x").parts[-3:] == ("var", "trees", "x.npz")


@pytest.mark.skipif(importlib.util.find_spec("common.stability") is None,
                    reason="common.stability not written yet")
def test_small_real_build_for_phantomx(tmp_path) -> None:
    params = tr.TreeParams(nodes=200, roots=2, explore_chains=16, explore_steps=40)
    incl = [(0.0, 0.0), (0.0, math.radians(-10.0))]
    factory = tr.stability_validity(MODEL)
    forest = tr.build_trees(MODEL, factory, incl, params, seed=1, progress=False)
    tr.check_structure(forest)
    node_incl = forest.node_inclination()
    for k, (roll, pitch) in enumerate(incl):
        codes = factory(roll, pitch)
        sel = np.flatnonzero(node_incl == k)
        assert sel.size >= params.nodes
        assert np.all(codes(forest.nodes[sel]) <= tr.CRITICAL)
        child = sel[forest.parent[sel] >= 0]
        edges = np.concatenate([
            tr.interpolate_edge(forest.nodes[forest.parent[i]], forest.nodes[i],
                               params.resolution) for i in child])
        assert np.all(codes(edges) <= tr.CRITICAL)
    back = tr.load(tr.save(forest, tmp_path / "phantomx.npz"), MODEL)
    assert np.array_equal(back.nodes, forest.nodes)


@pytest.mark.skipif(importlib.util.find_spec("common.stability") is None,
                    reason="common.stability not written yet")
def test_cli_build_then_info(tmp_path, capsys) -> None:
    out = tmp_path / "px.npz"
    argv = ["build", "--robot", "phantomx", "--inclinations", "-5:5:10", "--nodes", "60",
            "--roots", "2", "--seed", "3", "--out", str(out), "--quiet"]
    assert trees_cli.main(argv) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    trees = tr.load(out, MODEL)
    assert trees.meta["inclinations_deg"] == [[0.0, -5.0], [0.0, 5.0]]
    assert trees.meta["seed"] == 3 and trees.meta["validity"] == "common.stability"
    assert all(trees.nodes_of(k).size >= 60 for k in range(2))
    assert trees_cli.main(["info", str(out)]) == 0
    assert "-5.0" in capsys.readouterr().out


def test_cli_build_skips_the_slopes_the_legs_cannot_level_like_the_service(
        tmp_path, capsys) -> None:
    # The long legs cannot reach c_init on a -20° slope: the service builds the rest, and
    # so does the command, naming what it left out.
    out = tmp_path / "long.npz"
    argv = ["build", "--robot", "phantomx_long", "--inclinations", "-20,0", "--nodes", "40",
            "--roots", "2", "--out", str(out), "--quiet"]
    assert trees_cli.main(argv) == 0
    err = capsys.readouterr().err
    assert "no trees for roll +0°, pitch -20°" in err
    long = load_model("phantomx_long")
    assert tr.load(out, long).meta["inclinations_deg"] == [[0.0, 0.0]]
    assert trees_cli.main(argv[:4] + ["-20", *argv[5:]]) == 2
    assert "no inclination has a reachable c_init" in capsys.readouterr().err
