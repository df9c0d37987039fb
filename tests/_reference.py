"""Reference implementations for the tests, written independently of the package."""

from __future__ import annotations


def bresenham_cells(x0: int, y0: int, x1: int, y1: int) -> list[tuple[int, int]]:
    """The 4-connected Bresenham cells from start to end, inclusive."""
    cells = []
    x, y = x0, y0
    dx, dy = abs(x1 - x0), abs(y1 - y0)
    sx = 1 if x1 > x0 else -1
    sy = 1 if y1 > y0 else -1
    err = dx - dy
    while True:
        cells.append((x, y))
        if (x, y) == (x1, y1):
            return cells
        if err > 0:
            x += sx
            err -= 2 * dy
        else:
            y += sy
            err += 2 * dx


def edge_length_matrix(graph):
    """The graph's edge-length CSR from its edge list with numpy: what ``adjacency`` must equal."""
    import numpy as np
    from scipy.sparse import csr_matrix

    n = graph.n
    edges = graph.edges()
    rows, cols = edges[:, 0], edges[:, 1]
    x, y = graph.coords[:n, 0].astype(np.float64), graph.coords[:n, 1].astype(np.float64)
    d = np.hypot(x[rows] - x[cols], y[rows] - y[cols])
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    return csr_matrix((d, cols, indptr), shape=(n, n))


def assert_same_csr(a, b) -> None:
    """Same pattern, same entry order, bit-identical values."""
    import numpy as np

    assert a.shape == b.shape
    np.testing.assert_array_equal(a.indptr, b.indptr)
    np.testing.assert_array_equal(a.indices, b.indices)
    assert a.data.tobytes() == b.data.tobytes()


def outputs_and_gradients(net, batch):
    """(the network's detached outputs on ``batch``, its parameters' gradients of the sum of the
    squared finite outputs): one training-like forward and backward pass, for comparing paths."""
    import torch

    net.zero_grad()
    out = net(batch)
    out[torch.isfinite(out)].square().sum().backward()
    return out.detach(), [p.grad.clone() for p in net.parameters()]
