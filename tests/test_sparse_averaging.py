"""Edge-list solvers: agreement with dense CARA, recovery on k-NN graphs, degenerate graphs;
the package's import graph."""

import ast
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import earnet_jax
from earnet_jax import geometry
from earnet_jax import view_pairs as pairs
from earnet_jax.averaging import dense as averaging
from earnet_jax.averaging import sparse as sparse_averaging


def _knn_edges(points, k):
    """Unique undirected k-nearest-neighbour edges (i < j) of points `[N, 3]`."""
    _, nb = cKDTree(points).query(points, k + 1)
    e = np.sort(np.stack([np.repeat(np.arange(len(points)), k), nb[:, 1:].ravel()], 1), 1)
    e = np.unique(e, axis=0)
    return e[:, 0].astype(np.int32), e[:, 1].astype(np.int32)


def _measure(gt, edge_i, edge_j, rng, noise_deg):
    rel = gt[edge_j] @ np.swapaxes(gt[edge_i], -1, -2)
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), (len(edge_i), 3)))
    return noise.as_matrix() @ rel


def _errors_deg(pred, gt):
    """Per-camera error after chordal alignment, via scipy. `[N, 3, 3] x 2 -> [N]`."""
    s = Rotation.from_matrix(np.swapaxes(pred, -1, -2) @ gt).mean().as_matrix()
    return Rotation.from_matrix(np.swapaxes(pred @ s, -1, -2) @ gt).magnitude() * 180 / np.pi


@pytest.mark.parametrize("robust", [None, pytest.param("gm", marks=pytest.mark.slow)])
def test_sparse_matches_dense_on_complete_graph(x64, robust):
    n = 6
    rng = np.random.default_rng(0)
    gt = Rotation.random(n, random_state=rng).as_matrix()
    i, j = pairs.pair_indices(n)
    rel = jnp.asarray(_measure(gt, i, j, rng, 4.0))
    conf = jnp.asarray(rng.uniform(0.1, 1.0, len(i)))
    # Both from the CAI tree (the edge-list default for GM is the robust start).
    dense = averaging.cara(rel, conf, num_iterations=4, robust=robust, robust_start=False)
    sparse = sparse_averaging.sparse_cara(i, j, rel, conf, n, num_iterations=4, robust=robust,
                                          robust_start=False, cg_tol=1e-12, cg_maxiter=100)
    assert bool(dense.ok) and bool(sparse.ok)
    assert _errors_deg(np.asarray(sparse.rotations), np.asarray(dense.rotations)).max() < 1e-4


def test_exact_recovery_on_knn_graph(x64):
    rng = np.random.default_rng(1)
    n = 80
    i, j = _knn_edges(rng.uniform(size=(n, 3)), 5)
    gt = Rotation.random(n, random_state=rng).as_matrix()
    rel = _measure(gt, i, j, rng, 0.0)
    res = sparse_averaging.sparse_cara(i, j, rel, rng.uniform(0.1, 1, len(i)), n,
                                       num_iterations=3, cg_tol=1e-10)
    assert bool(res.ok)
    assert _errors_deg(np.asarray(res.rotations), gt).max() < 1e-4


def test_sparse_cao_gradients(x64):
    n = 5
    rng = np.random.default_rng(2)
    i, j = pairs.pair_indices(n)
    rel = jnp.asarray(_measure(Rotation.random(n, random_state=rng).as_matrix(), i, j, rng, 5.0))
    conf = jnp.asarray(rng.uniform(0.2, 1, len(i)))
    tree = sparse_averaging.SpanningTree(i, j, np.asarray(conf), n)
    v = jnp.asarray(rng.normal(0, 0.05, (len(i), 3)))

    @jax.jit
    def f(v, conf):
        r = geometry.exp_so3(v) @ rel
        start = averaging.chain_tree(jnp.asarray(tree.parent), tree.to_parent(r))
        return sparse_averaging.sparse_cao(i, j, r, conf, start, num_images=n, num_iterations=2,
                                           cg_tol=1e-12, cg_maxiter=50)

    check_grads(f, (v, conf), order=1, modes=("rev",))


def _kruskal_forest(edge_i, edge_j, weights, n):
    """Edge ids of the maximum spanning forest by Kruskal with union-find (brute-force
    reference), and the number of components of the edges of positive weight."""
    def find(parent, v):
        while parent[v] != v:
            parent[v] = parent[parent[v]]
            v = parent[v]
        return v

    forest, parent = set(), list(range(n))
    for e in np.argsort(-weights, kind="stable"):
        a, b = find(parent, edge_i[e]), find(parent, edge_j[e])
        if a != b:
            parent[a] = b
            forest.add(int(e))
    positive = list(range(n))
    for e in np.flatnonzero(weights > 0):
        a, b = find(positive, edge_i[e]), find(positive, edge_j[e])
        positive[a] = b
    return forest, len({find(positive, v) for v in range(n)})


@pytest.mark.parametrize("seed", range(6))
def test_spanning_tree_is_the_maximum_forest(seed):
    """SpanningTree against Kruskal: the same edges (distinct weights: a unique forest;
    with tied zero weights, the same number and total weight), each vertex's parent edge
    joins it to its parent (`flip` says which end it is), the parents reach a root
    without cycles, one root a component, and `connected` as the components of the
    positive edges say. Sparse random graphs are often forests; every third has zero
    weights."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(20, 60))
    e = rng.integers(0, n, (int(rng.integers(n // 2, 3 * n)), 2))
    e = np.unique(np.sort(e[e[:, 0] != e[:, 1]], 1), axis=0)
    e[::2] = e[::2, ::-1]  # both orientations
    i, j = e[:, 0], e[:, 1]
    w = rng.permutation(len(i)) / len(i) + 0.5 / len(i)
    if seed % 3 == 0:
        w[rng.uniform(size=len(i)) < 0.3] = 0.0
    tree = sparse_averaging.SpanningTree(i, j, w, n)
    forest, components = _kruskal_forest(i, j, w, n)
    roots = np.flatnonzero(tree.parent == np.arange(n))
    edges = tree.parent_edge[tree.parent_edge >= 0]
    if seed % 3:
        assert set(edges.tolist()) == forest
    assert len(edges) == len(forest) and w[edges].sum() == pytest.approx(w[list(forest)].sum())
    assert len(roots) == n - len(forest) and tree.root in roots
    assert np.all(tree.parent_edge[roots] == -1)
    v = np.flatnonzero(tree.parent_edge >= 0)
    pe = tree.parent_edge[v]
    np.testing.assert_array_equal(np.where(tree.flip[v], i[pe], j[pe]), v)
    np.testing.assert_array_equal(np.where(tree.flip[v], j[pe], i[pe]), tree.parent[v])
    up = np.arange(n)
    for _ in range(n):
        up = tree.parent[up]
    assert np.all(np.isin(up, roots))
    assert tree.connected == (components == 1)


def test_disconnected_and_zero_weights():
    rng = np.random.default_rng(3)
    pts = rng.uniform(size=(40, 3))
    pts[20:] += 10.0  # two clusters that no k-NN edge joins
    i, j = _knn_edges(pts, 4)
    assert not np.any((i < 20) != (j < 20))
    gt = Rotation.random(40, random_state=rng).as_matrix()
    rel = jnp.asarray(_measure(gt, i, j, rng, 2.0), jnp.float32)
    for conf in (np.ones(len(i)), np.zeros(len(i))):
        res = sparse_averaging.sparse_cara(i, j, rel, conf, 40, num_iterations=3)
        assert not bool(res.ok)
        assert bool(jnp.all(jnp.isfinite(res.rotations)))
        classical = sparse_averaging.classical_robust_averaging_edges(i, j, rel, conf, 40)
        assert not classical.ok and np.all(np.isfinite(classical.rotations))
    # Within each cluster the forest start plus CAO still recovers the rotations.
    res = sparse_averaging.sparse_cara(i, j, rel, np.ones(len(i)), 40, num_iterations=3)
    assert _errors_deg(np.asarray(res.rotations[:20], np.float64), gt[:20]).mean() < 2.0


def test_bad_edge_lists_raise():
    rel, conf = np.tile(np.eye(3), (3, 1, 1)), np.ones(3)
    cases = (((np.array([0, 1, 2]), np.array([1, 2, 4])), r"1 edges have an index outside \[0, 4"),
             ((np.array([0, 1, 2]), np.array([1, 1, 3])), "1 edges join a camera to itself"),
             ((np.array([0, 1, 2]), np.array([1, 0, 3])), "1 edges repeat another's pair"),
             ((np.array([0, 1]), np.array([1, 2])), r"must be \[E\], \[E\], \[E, 3, 3\]"),
             ((np.array([0.0, 1, 2]), np.array([1, 2, 3])), "edge indices must be integers"))
    for (i, j), message in cases:
        with pytest.raises(ValueError, match=message):
            sparse_averaging.sparse_cara(i, j, rel, conf, 4)


def test_non_finite_measurements_give_identities_not_ok(caplog):
    rng = np.random.default_rng(5)
    i, j = _knn_edges(rng.uniform(size=(30, 3)), 4)
    rel = _measure(Rotation.random(30, random_state=rng).as_matrix(), i, j, rng, 1.0)
    rel[3, 0, 0] = np.nan
    for robust in (None, "gm"):
        res = sparse_averaging.sparse_cara(i, j, rel, np.ones(len(i)), 30, robust=robust)
        assert not bool(res.ok)
        np.testing.assert_array_equal(res.rotations, np.broadcast_to(np.eye(3), (30, 3, 3)))
    assert caplog.text.count(f"1 of {len(i)} edges are not finite") == 2


def test_classical_robust_averaging_rejects_outliers():
    rng = np.random.default_rng(4)
    n, noise = 150, 2.0
    i, j = _knn_edges(rng.uniform(size=(n, 3)), 8)
    gt = Rotation.random(n, random_state=rng).as_matrix()
    rel = _measure(gt, i, j, rng, noise)
    outlier = rng.uniform(size=len(i)) < 0.1
    rel[outlier] = Rotation.random(int(outlier.sum()), random_state=rng).as_matrix()
    ones = np.ones(len(i))
    robust = sparse_averaging.classical_robust_averaging_edges(i, j, rel, ones, n)
    plain = sparse_averaging.classical_robust_averaging_edges(i, j, rel, ones, n,
                                                              l1_iterations=0, robust=None,
                                                              irls_iterations=5)
    assert robust.ok
    assert np.median(_errors_deg(robust.rotations, gt)) < noise
    assert np.median(_errors_deg(plain.rotations, gt)) > 2 * noise


def _import_graph():
    """`{module: earnet_jax modules it imports}`, function-level imports included, for
    every module of the package (`from earnet_jax import x` counts as importing x)."""
    root = pathlib.Path(earnet_jax.__file__).parent
    files = {}
    for path in root.rglob("*.py"):
        parts = ("earnet_jax", *path.relative_to(root).with_suffix("").parts)
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the package, `level - 1` packages up
                    up = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                targets.update(f"{base}.{a.name}" if f"{base}.{a.name}" in files else base
                               for a in node.names)
        graph[name] = {t for t in targets if t in files and t != name}
    return graph


def _find_cycle(graph):
    """A cycle `[m, ..., m]` of a graph `{node: successors}`, or None (depth first)."""
    acyclic = set()

    def visit(node, path):
        if node in path:
            return path[path.index(node):] + [node]
        if node in acyclic:
            return None
        for succ in sorted(graph[node]):
            found = visit(succ, path + [node])
            if found:
                return found
        acyclic.add(node)
        return None

    return next(filter(None, (visit(node, []) for node in sorted(graph))), None)


def test_package_import_graph_has_no_cycle():
    """`import earnet_jax.averaging.sparse` (or any module) imports nothing that imports it."""
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    graph = _import_graph()
    # The parser sees module-level and function-level imports.
    assert "earnet_jax.averaging.dense" in graph["earnet_jax.averaging.sparse"]
    assert "earnet_jax.averaging.sparse" in graph["earnet_jax.evaluation.classical"]
    cycle = _find_cycle(graph)
    assert cycle is None, " -> ".join(cycle)
