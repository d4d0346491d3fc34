"""A forward skinning field: canonical point -> skinning weights over the bones (SNARF Sec. 3.2).

    w(x_c) = softmax(s * f(x_c))          f an MLP, s = 20 sharpens the logits

or SNARF's hierarchical softmax along the kinematic tree, which starts every point on "its"
bone and converges faster: each joint with children keeps a sigmoid share of the mass of its
subtree and passes the rest on, split among its children by a softmax when it has several.

Legend: ``N`` points, ``J`` bones, ``C`` conditioning features.
"""

from __future__ import annotations

import torch
from torch import nn

from .._checks import check_index, check_number, check_tensor, check_weights
from ..encoding import PositionalEncoding, encode_with_condition
from ..mlp import ImplicitMLP
from ..training import descend


class HierarchicalSoftmax(nn.Module):
    """Logits (N, L) -> weights (N, J) that sum to one, following the tree ``parents``.

    L = (number of joints with children) + (number of children of joints with several).
    """

    def __init__(self, parents):
        super().__init__()
        parents = [int(p) for p in parents]
        self.parents = parents
        children = {j: [c for c, p in enumerate(parents) if p == j] for j in range(len(parents))}
        self.gate = {j: i for i, j in enumerate(j for j in children if children[j])}
        split, n = {}, len(self.gate)
        for j, cs in children.items():
            if len(cs) > 1:
                split[j] = list(range(n, n + len(cs)))
                n += len(cs)
        self.child_lists, self.split, self.num_logits = children, split, n

        # log w_j is a sum of terms along the path from the root: log(1 - gate) and the split
        # share at every ancestor, log(gate) at j itself; one 0/1 matrix adds them all
        G, J = len(self.gate), len(parents)
        paths = torch.zeros(2 * G + (n - G), J)
        for j in range(J):
            if children[j]:
                paths[self.gate[j], j] = 1
            node = j
            while parents[node] >= 0:
                a = parents[node]
                paths[G + self.gate[a], j] = 1
                if a in split:
                    paths[G + split[a][children[a].index(node)], j] = 1
                node = a
        self.register_buffer("paths", paths, persistent=False)

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        check_tensor("logits", logits, ("N", self.num_logits))
        G = len(self.gate)
        gates = logits[:, :G]
        shares = [
            torch.log_softmax(logits[:, idx[0] : idx[-1] + 1], -1) for idx in self.split.values()
        ]
        terms = torch.cat(
            [nn.functional.logsigmoid(gates), nn.functional.logsigmoid(-gates), *shares], -1
        )
        return (terms @ self.paths.to(terms.dtype)).exp()


class SkinningField(nn.Module):
    """x_c (N, 3) [, cond (N, C)] -> weights (N, J).

    SNARF's defaults: an MLP of depth 4 and width 128 without positional encoding, logits scaled
    by 20.
    """

    def __init__(
        self,
        num_bones: int = 24,
        parents=None,
        width: int = 128,
        depth: int = 4,
        frequencies: int = 0,
        cond_features: int = 0,
        scale: float = 20.0,
    ):
        """Build the encoding, the MLP and the softmax.

        Args:
            num_bones: J, the bones.
            parents: (J,) kinematic tree; given, it switches on the hierarchical softmax
                (:class:`HierarchicalSoftmax`); None: a plain softmax over J logits.
            width: the MLP's hidden size (SNARF: 128).
            depth: its linear layers (SNARF: 4).
            frequencies: positional-encoding frequencies (SNARF: 0, none).
            cond_features: C, the size of the condition (0: none).
            scale: the logits' factor before the softmax (SNARF: 20).
        """
        super().__init__()
        self.encoding = PositionalEncoding(3, frequencies)
        self.cond_features, self.scale, self.num_bones = cond_features, scale, num_bones
        self.softmax = HierarchicalSoftmax(parents) if parents is not None else None
        out = self.softmax.num_logits if self.softmax is not None else num_bones
        self.mlp = ImplicitMLP(self.encoding.out_features + cond_features, out, width, depth)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        h = encode_with_condition(self.encoding, x, cond, self.cond_features)
        logits = self.scale * self.mlp(h)
        if self.softmax is not None:
            return self.softmax(logits)
        return torch.softmax(logits, -1)


def fit_to_body(
    field: SkinningField,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    weights: torch.Tensor,
    steps: int,
    lr: float = 3e-3,
    seed: int = 0,
) -> float:
    """Fit an unconditioned field to a body's weights around its canonical surface.

    Targets: the vertex-weight field (k = 10, float64) at the vertices and at 20 000 surface
    samples moved by N(0, (1 cm)^2) per axis; cross-entropy, Adam, batches of 1024.

    Args:
        field: the skinning field, unconditioned, with J bones; left frozen
            (``requires_grad_(False)``).
        vertices: (V, 3) the canonical body's vertices.
        faces: (F, 3) its triangles.
        weights: (V, J) its skinning weights.
        steps: Adam steps, >= 0.
        lr: Adam's learning rate.
        seed: seeds the surface samples and the batches.

    Returns:
        float: the mean L1 weight error on those points.
    """
    import trimesh

    from ..body.vertex_weights import VertexWeights

    check_tensor("vertices", vertices, ("V", 3), dims := {}, finite=True)
    check_tensor("weights", weights, ("V", field.num_bones), dims)
    check_weights("weights", weights)
    check_tensor("faces", faces, ("F", 3), floating=False)
    check_index("faces", faces, len(vertices), "vertex indices")
    check_number("steps", steps, 0, integer=True)
    g = torch.Generator().manual_seed(seed)
    mesh = trimesh.Trimesh(vertices.detach().cpu().numpy(), faces.cpu().numpy(), process=False)
    samples, _ = trimesh.sample.sample_surface(mesh, 20000, seed=seed)
    noise = 0.01 * torch.randn(20000, 3, generator=g)  # drawn on the CPU generator's device
    x = torch.cat([vertices.detach().cpu(), torch.tensor(samples).float() + noise]).to(vertices)
    target = VertexWeights(vertices.double(), weights.double())(x.double()).float()
    optimiser = torch.optim.Adam(field.parameters(), lr=lr)
    for _ in range(steps):
        i = torch.randint(len(x), (1024,), generator=g).to(x.device)
        loss = -(target[i] * torch.log(field(x[i]).clamp_min(1e-8))).sum(-1).mean()
        descend(optimiser, loss)
    field.requires_grad_(False)
    with torch.no_grad():
        return (field(x) - target).abs().sum(-1).mean().item()
