"""Random SE(3)/Sim(3) and camera helpers for the geometry tests."""

from __future__ import annotations

import torch


def random_rotation(*batch: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """Uniform random proper rotations (*batch, 3, 3) via QR with sign fixes."""
    q, r = torch.linalg.qr(torch.randn(*batch, 3, 3, generator=generator, dtype=dtype))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[..., None, :]
    det = torch.linalg.det(q)
    q[..., :, 2] = q[..., :, 2] * det[..., None]
    return q


def random_se3(*batch: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    from egomono4d.geometry import make_transform

    rotation = random_rotation(*batch, generator=generator, dtype=dtype)
    translation = torch.randn(*batch, 3, generator=generator, dtype=dtype)
    return make_transform(rotation, translation)


def pinhole(height: int, width: int, dtype=torch.float64) -> torch.Tensor:
    """Pixel K with fx=fy=0.9·W and a slightly off-centre principal point."""
    return torch.tensor(
        [[0.9 * width, 0.0, 0.52 * width], [0.0, 0.9 * width, 0.48 * height], [0.0, 0.0, 1.0]], dtype=dtype
    )
