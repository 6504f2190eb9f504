"""The vehicle's OBB binary hierarchy (paper section 3.2) with eq. 8 equivalent normals.

Built once when a vehicle is loaded (`obb_build`: box fits and split rules): the root box
holds the whole mesh, each inner node splits its triangles in two along one of its box's
axes, and leaves hold at most `leaf_size` triangles. All arrays are in the vehicle frame
(x forward, y left, z up) in metres, float32 / int32, so they can go to the GPU as they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grass_sim.errors import ParameterError
from grass_sim.vehicle.obb_build import (  # noqa: F401 - the split constants re-exported
    BALANCE,
    build_nodes,
    GROUND_HEIGHT,
    LOOKAHEAD_DEPTH,
    SPLITS,
)


@dataclass(eq=False)
class ObbTree:
    """OBB binary hierarchy of a vehicle mesh; node 0 is the root, children follow parents.

    Nodes are stored breadth first, so the nodes of one depth are contiguous. Every node,
    inner or leaf, owns the contiguous triangle range `triangles[tri_start : tri_start +
    tri_count]`, and the two children's ranges split their parent's range in two.
    """

    center: np.ndarray
    """(N, 3) float32 box centres, vehicle frame [m]."""
    axes: np.ndarray
    """(N, 3, 3) float32; rows are the box's unit axes u, v, w (orthonormal, right-handed)."""
    half: np.ndarray
    """(N, 3) float32 half extents along u, v, w [m], `pad` included."""
    eqn: np.ndarray
    """(N, 3) float32 equivalent normal of eq. 8, sum(S_i N_i) / sum(S_i), not renormalised
    (its length is 1 for a flat node and near 0 for a closed one); zero if the node has no
    area."""
    area: np.ndarray
    """(N,) float32 total triangle area of the node [m^2]."""
    left: np.ndarray
    """(N,) int32 index of the first child, -1 for a leaf."""
    right: np.ndarray
    """(N,) int32 index of the second child, -1 for a leaf."""
    depth: np.ndarray
    """(N,) int32 depth, root = 0."""
    tri_start: np.ndarray
    """(N,) int32 first triangle of the node's range."""
    tri_count: np.ndarray
    """(N,) int32 number of triangles in the node's range."""
    triangles: np.ndarray
    """(T, 3, 3) float32 triangle vertices [m], reordered so that node ranges are contiguous."""
    tri_normals: np.ndarray
    """(T, 3) float32 unit normals of `triangles` (right-hand rule; zero if degenerate)."""
    tri_order: np.ndarray
    """(T,) int32: `triangles[k]` is face `tri_order[k]` of the input."""

    @classmethod
    def build(cls, vertices: np.ndarray, faces: np.ndarray, *, leaf_size: int = 4,
              pad: float = 1e-4, split: str = 'ground') -> 'ObbTree':
        """Build the hierarchy top-down.

        Args:
            vertices: (V, 3) vertex positions, vehicle frame [m].
            faces: (F, 3) integer vertex indices, F >= 1; normals follow the right-hand rule.
            leaf_size: Most triangles in a leaf (>= 1).
            pad: Margin added to every half extent [m] (>= 0).
            split: 'ground' (the default: separate what reaches the grass from what stays
                above it, see `obb_build`), 'sah' (surface area heuristic),
                'volume' (summed child volume) or 'median' (median of the
                centroids along the longest box axis); see the module docstring.

        Returns:
            The tree.

        Raises:
            ParameterError: Naming `leaf_size`, `pad`, `split`, `vertices` or `faces` when
                invalid.
        """
        nodes, tris, normals, order = build_nodes(
            np.asarray(vertices, dtype=np.float64), np.asarray(faces), leaf_size, pad, split)
        return cls._from_lists(nodes, tris, normals, order)

    @classmethod
    def _from_lists(cls, nodes: dict[str, list], tris: np.ndarray, normals: np.ndarray,
                    order: np.ndarray) -> 'ObbTree':
        """Pack the per-node lists and the reordered triangles into the tree's arrays."""
        f32, i32 = np.float32, np.int32
        return cls(center=np.array(nodes['center'], f32).reshape(-1, 3),
                   axes=np.array(nodes['axes'], f32).reshape(-1, 3, 3),
                   half=np.array(nodes['half'], f32).reshape(-1, 3),
                   eqn=np.array(nodes['eqn'], f32).reshape(-1, 3),
                   area=np.array(nodes['area'], f32),
                   left=np.array(nodes['left'], i32), right=np.array(nodes['right'], i32),
                   depth=np.array(nodes['depth'], i32),
                   tri_start=np.array(nodes['start'], i32),
                   tri_count=np.array(nodes['count'], i32),
                   triangles=tris[order].astype(f32), tri_normals=normals[order].astype(f32),
                   tri_order=order.astype(i32))

    @property
    def node_count(self) -> int:
        """Number of nodes N."""
        return int(len(self.center))

    @property
    def triangle_count(self) -> int:
        """Number of triangles T."""
        return int(len(self.triangles))

    @property
    def max_depth(self) -> int:
        """Depth of the deepest leaf (0 for a tree that is one leaf)."""
        return int(self.depth.max())

    @property
    def is_leaf(self) -> np.ndarray:
        """(N,) bool, True for leaves."""
        return self.left < 0

    def cut(self, depth: int) -> np.ndarray:
        """Nodes that act at collision precision `depth`.

        Args:
            depth: Tree depth, >= 0 (0 = root box only; any depth beyond `max_depth`, such as
                `config.EXACT_DEPTH`, gives the leaves).

        Returns:
            (K,) int32 node indices, ascending: the nodes at that depth plus the leaves above
            it; together their triangle ranges cover every triangle exactly once.

        Raises:
            ParameterError: If `depth` is not an integer >= 0.
        """
        if isinstance(depth, bool) or not isinstance(depth, (int, np.integer)) or depth < 0:
            raise ParameterError(f'depth must be an integer >= 0, got {depth!r}')
        mask = (self.depth == depth) | (self.is_leaf & (self.depth < depth))
        return np.flatnonzero(mask).astype(np.int32)

    def terminal(self, depth: int, size: float | None = None) -> np.ndarray:
        """(N,) bool: the nodes where a descent stops (paper §3.2's precision, by size too).

        Args:
            depth: A node this deep or deeper is terminal (>= 0; 0 = the root).
            size: With a size [m], a node whose box's largest edge (2 * max half extent, pad
                included) is at most `size` is terminal too (`auto` precision).

        Returns:
            leaf, or depth >= `depth`, or (with `size`) largest edge <= `size`.
        """
        out = self.is_leaf | (self.depth >= depth)
        if size is not None:
            out |= 2.0 * self.half.astype(np.float64).max(axis=1) <= size
        return out

    def frontier(self, terminal: np.ndarray) -> np.ndarray:
        """The terminal nodes a descent that stops at `terminal` nodes can reach.

        Args:
            terminal: (N,) bool, e.g. from `terminal`.

        Returns:
            (K,) int32 node indices, ascending: the terminal nodes none of whose ancestors is
            terminal; their triangle ranges cover every triangle exactly once (for
            `terminal(d)` these are `cut(d)`).
        """
        reach = np.zeros(self.node_count, dtype=bool)
        reach[0] = True
        for d in range(self.max_depth):         # breadth first: parents before children
            open_ = np.flatnonzero((self.depth == d) & reach & ~terminal)
            reach[self.left[open_]] = True
            reach[self.right[open_]] = True
        return np.flatnonzero(reach & terminal).astype(np.int32)

    def children_inside(self, tol: float = 1.0e-5) -> np.ndarray:
        """(N,) bool: True where both children's boxes lie inside the node's own box.

        A segment that meets such a child meets the node too, so a descent may test the
        children without testing the node first and finds the same hits (up to `tol` [m], the
        margin allowed for boxes that share a face with their parent). Leaves are False.
        """
        corners = self.node_corners()
        out = np.zeros(self.node_count, dtype=bool)
        inner = np.flatnonzero(~self.is_leaf)
        out[inner] = True
        for child in (self.left[inner], self.right[inner]):
            q = np.einsum('kcj,kij->kci', corners[child] - self.center[inner, None, :],
                          self.axes[inner].astype(np.float64))
            out[inner] &= np.all(np.abs(q) <= self.half[inner, None, :] + tol, axis=(1, 2))
        return out

    def node_corners(self) -> np.ndarray:
        """(N, 8, 3) float64 corners of every node's box, vehicle frame [m]."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                         dtype=np.float64)
        local = signs[None] * self.half.astype(np.float64)[:, None, :]
        return self.center.astype(np.float64)[:, None, :] + local @ self.axes.astype(np.float64)

    def root_aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of the root box (it holds every triangle), for culling cells.

        Deeper boxes may poke out of their parent's box (see `all_boxes_aabb`); a descent that
        only tests a node's children after the node itself was hit never reaches beyond the
        root box, so these bounds suffice for it.

        Returns:
            (lo, hi), each (3,) float64, vehicle frame [m].
        """
        return self._aabb(np.array([0]))

    def all_boxes_aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of the union of every node's box, vehicle frame [m].

        Use these instead of `root_aabb` to cull for a test that checks the nodes of a cut
        directly, without testing their ancestors first.
        """
        return self._aabb(np.arange(self.node_count))

    def _aabb(self, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) float64 axis-aligned bounds of the boxes of `nodes` [m]."""
        axes = self.axes[nodes].astype(np.float64)
        ext = (np.abs(axes) * self.half[nodes].astype(np.float64)[:, :, None]).sum(axis=1)
        center = self.center[nodes].astype(np.float64)
        return (center - ext).min(axis=0), (center + ext).max(axis=0)

    def __repr__(self) -> str:
        return (f'ObbTree(nodes={self.node_count}, triangles={self.triangle_count}, '
                f'max_depth={self.max_depth})')
