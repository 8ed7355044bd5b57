"""Frame F helpers (model/frame.py): the rotation and the per-row translation give the
textbook values, in eager mode and on the flat path a graph export takes."""

from __future__ import annotations

import pytest
import torch

from eqdrive_ros.model.frame import to_frame, translate


def test_to_frame_rotates_points_onto_the_heading() -> None:
    g = torch.Generator().manual_seed(0)
    p = torch.randn(5, 3, 4, 2, generator=g, dtype=torch.float64)
    heading = torch.nn.functional.normalize(torch.randn(5, 2, generator=g, dtype=torch.float64), dim=-1)
    out = to_frame(p, heading, scale=2.0)
    c, s = heading[:, 0, None, None], heading[:, 1, None, None]
    assert out.shape == p.shape
    assert torch.allclose(out[..., 0], 2.0 * (c * p[..., 0] + s * p[..., 1]), atol=1e-12)
    assert torch.allclose(out[..., 1], 2.0 * (c * p[..., 1] - s * p[..., 0]), atol=1e-12)
    # the heading itself lands on the x axis; an empty batch keeps its shape
    assert torch.allclose(to_frame(heading.unsqueeze(1), heading)[:, 0], torch.tensor([1.0, 0.0], dtype=torch.float64))
    assert to_frame(torch.zeros(0, 3, 2), torch.zeros(0, 2)).shape == (0, 3, 2)


@pytest.mark.parametrize("exporting", [False, True])
def test_translate_adds_one_offset_per_row(monkeypatch: pytest.MonkeyPatch, exporting: bool) -> None:
    monkeypatch.setattr(torch.compiler, "is_exporting", lambda: exporting)
    g = torch.Generator().manual_seed(1)
    p = torch.randn(4, 3, 5, 2, generator=g)
    offset = torch.randn(4, 2, generator=g) * 100.0
    out = translate(p, offset)
    assert out.shape == p.shape
    assert torch.equal(out, p + offset[:, None, None, :])  # the same additions, bit for bit
    assert torch.equal(translate(p, -offset), p - offset[:, None, None, :])
    assert translate(torch.zeros(0, 3, 2), torch.zeros(0, 2)).shape == (0, 3, 2)
