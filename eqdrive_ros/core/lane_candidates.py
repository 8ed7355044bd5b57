"""Lane candidate paths: where an agent could drive, read off the lane graph.

For one agent at position p with heading u (unit, or 0 when it is not moving):

1. **Start lanes**: the lanes near p whose direction at p's projection is within
   ``max_heading_deg`` of u (any direction when u = 0), nearest first, at most
   ``start_lanes`` of those within ``start_radius_m``; when there is none, the nearest
   heading-compatible lane within ``fallback_radius_m``, else the nearest lane of any
   direction there.
2. **Paths**: from every start lane, every chain of successors that reaches ``ahead_m``
   past the projection (branching at junctions, depth-first, first successor first,
   at most ``max_paths_per_start``; a dead end ends a path early), extended
   ``behind_m`` back through first predecessors.
3. **Resampling**: each path is sampled at ``num_points`` uniformly spaced arc lengths
   from ``behind_m`` behind the projection to ``ahead_m`` ahead, so point
   ``round(behind_m / spacing)`` is the projection itself. Where the path ends sooner (the
   map stops, a dead end) it goes straight on along its end segment.
4. Paths that stay within ``duplicate_m`` of an earlier path of the same agent (at
   every 9th point) are dropped (two start lanes that meet, branches that part beyond
   the horizon); the first ``count`` remain, in the order above.

All choices use distances and angles only, so they rotate and translate with the scene.
The graph search is per agent (a handful of lanes each); the geometry is one vectorised
pass over every candidate of every agent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from eqdrive_ros.core.lane_map import LaneMap

TANGENT_STEP_M = 0.5  # half-width of the finite difference giving a lane's direction
END_SLACK_M = 1e-6  # a projection this close to a lane end is "at" the end
DUPLICATE_PROBE_STRIDE = 9  # duplicates are judged on every 9th point (12 of 100, both ends)


@dataclass(frozen=True)
class CandidateConfig:
    """How lane candidate paths are chosen and sampled (see the module docstring)."""

    count: int = 10  # L: candidates per agent
    num_points: int = 100  # K
    behind_m: float = 20.0
    ahead_m: float = 79.0
    start_lanes: int = 2
    start_radius_m: float = 4.0
    fallback_radius_m: float = 20.0
    max_heading_deg: float = 60.0
    query_lanes: int = 12  # nearest lanes examined per agent
    max_paths_per_start: int = 8
    max_depth: int = 24  # lanes chained ahead of a start lane at most
    duplicate_m: float = 0.5


def _forward_chains(lane_map: LaneMap, start: int, remaining: float, need: float, max_paths: int,
                    max_depth: int, lengths: np.ndarray) -> list[list[int]]:
    """Successor chains after ``start`` (lane indices, start excluded) that cover ``need`` m
    given ``remaining`` m left on the start lane; depth-first, first successor first."""
    out: list[list[int]] = []
    stack: list[tuple[list[int], float]] = [([], remaining)]
    while stack and len(out) < max_paths:
        chain, covered = stack.pop()
        last = chain[-1] if chain else start
        nxt = lane_map.successors[last]
        if covered >= need or len(chain) >= max_depth or len(nxt) == 0:
            out.append(chain)
            continue
        seen = {start, *chain}
        options = [int(j) for j in nxt if int(j) not in seen]  # no loops
        if not options:
            out.append(chain)
            continue
        for j in reversed(options):  # pushed in reverse: the first successor is explored first
            stack.append((chain + [j], covered + float(lengths[j])))
    return out


def _backward_chain(lane_map: LaneMap, start: int, covered: float, need: float, max_depth: int,
                    lengths: np.ndarray) -> list[int]:
    """First-predecessor chain before ``start`` (nearest first) covering ``need`` m."""
    chain: list[int] = []
    seen = {start}
    cur = start
    while covered < need and len(chain) < max_depth:
        preds = [int(j) for j in lane_map.predecessors[cur] if int(j) not in seen]
        if not preds:
            break
        cur = preds[0]
        seen.add(cur)
        chain.append(cur)
        covered += float(lengths[cur])
    return chain


def start_lanes(lane_map: LaneMap, points: np.ndarray, headings: np.ndarray,
                cfg: CandidateConfig) -> tuple[list[list[int]], list[list[float]]]:
    """Start lanes and the projection arc on each, per point: ([F][n], [F][n])."""
    hits = lane_map.nearest_many(points, cfg.query_lanes, cfg.fallback_radius_m)  # [F, Q]
    mask = hits.mask
    lane = np.where(mask, hits.lane, 0)
    tangent = (lane_map.sample(lane, hits.arc + TANGENT_STEP_M)
               - lane_map.sample(lane, hits.arc - TANGENT_STEP_M))  # [F, Q, 2]
    norm = np.sqrt((tangent * tangent).sum(-1))
    cos = (tangent * headings[:, None, :]).sum(-1) / np.maximum(norm, 1e-9)  # [F, Q]
    moving = (headings * headings).sum(-1) > 0.5  # [F] a unit heading is known
    compat = mask & (~moving[:, None] | (cos >= math.cos(math.radians(cfg.max_heading_deg))))
    # a projection pinned to a lane's start (end) while the lane has a predecessor
    # (successor) belongs to that neighbour lane: the same path, found from there
    pinned = ((hits.arc <= END_SLACK_M) & (lane_map.num_predecessors[lane] > 0)) | \
             ((hits.arc >= lane_map.lane_lengths()[lane] - END_SLACK_M) & (lane_map.num_successors[lane] > 0))
    mask = mask & ~pinned
    compat &= ~pinned
    close = compat & (hits.distance <= cfg.start_radius_m)
    lanes_out: list[list[int]] = []
    arcs_out: list[list[float]] = []
    for f in range(len(points)):
        if close[f].any():
            cols = np.flatnonzero(close[f])[: cfg.start_lanes]
        elif compat[f].any():
            cols = np.flatnonzero(compat[f])[:1]
        elif mask[f].any():
            cols = np.flatnonzero(mask[f])[:1]
        else:
            cols = np.zeros(0, dtype=np.int64)
        lanes_out.append([int(hits.lane[f, c]) for c in cols])
        arcs_out.append([float(hits.arc[f, c]) for c in cols])
    return lanes_out, arcs_out


def lane_candidates(lane_map: LaneMap | None, points: np.ndarray, headings: np.ndarray,
                    cfg: CandidateConfig) -> tuple[np.ndarray, np.ndarray]:
    """Candidate paths of F agents: ([F, L, K, 2] float64 map frame, [F, L] bool mask).

    ``points`` [F, 2] float64 map frame; ``headings`` [F, 2] unit direction of travel, or
    zero rows for agents whose direction is unknown (standing still).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    headings = np.asarray(headings, dtype=np.float64).reshape(-1, 2)
    n_f, L, K = len(points), cfg.count, cfg.num_points
    out = np.zeros((n_f, L, K, 2))
    mask = np.zeros((n_f, L), dtype=bool)
    if lane_map is None or len(lane_map) == 0 or n_f == 0 or L == 0:
        return out, mask
    lengths = lane_map.lane_lengths()
    starts, arcs = start_lanes(lane_map, points, headings, cfg)
    # 1. graph search per agent: every candidate as (agent, lane sequence, offset of each lane)
    owner: list[int] = []
    seqs: list[list[int]] = []
    offs: list[list[float]] = []
    anchor: list[float] = []  # arc of the projection from the start lane's start
    for f in range(n_f):
        for lane, s0 in zip(starts[f], arcs[f]):
            remaining = float(lengths[lane]) - s0
            back = _backward_chain(lane_map, lane, s0, cfg.behind_m, cfg.max_depth, lengths)
            back_offs, acc = [], 0.0
            for j in back:  # nearest predecessor first: negative offsets
                acc -= float(lengths[j])
                back_offs.append(acc)
            for chain in _forward_chains(lane_map, lane, remaining, cfg.ahead_m, cfg.max_paths_per_start,
                                         cfg.max_depth, lengths):
                seq = back[::-1] + [lane] + chain
                o, acc = [], float(lengths[lane])
                for j in chain:
                    o.append(acc)
                    acc += float(lengths[j])
                offs.append(back_offs[::-1] + [0.0] + o)
                seqs.append(seq)
                owner.append(f)
                anchor.append(s0)
    if not seqs:
        return out, mask
    # 2. sample every candidate at K arc lengths in one pass
    n_c, depth = len(seqs), max(len(q) for q in seqs)
    seq_arr = np.zeros((n_c, depth), dtype=np.int64)  # [C, P] lane indices (padded: repeat last)
    off_arr = np.full((n_c, depth), np.inf)  # [C, P] offset of each lane (padded: inf)
    n_lanes = np.array([len(q) for q in seqs])  # [C]
    for c, (q, o) in enumerate(zip(seqs, offs)):
        seq_arr[c, : len(q)] = q
        seq_arr[c, len(q):] = q[-1]
        off_arr[c, : len(o)] = o
    spacing = (cfg.behind_m + cfg.ahead_m) / max(K - 1, 1)
    u = np.asarray(anchor)[:, None] - cfg.behind_m + spacing * np.arange(K)  # [C, K] arc from start lane start
    j = (u[:, :, None] >= off_arr[:, None, :]).sum(-1) - 1  # [C, K] which lane of the sequence
    j = np.clip(j, 0, n_lanes[:, None] - 1)
    lane_k = np.take_along_axis(seq_arr, j, axis=1)  # [C, K]
    local = u - np.take_along_axis(off_arr, j, axis=1)  # [C, K] arc on that lane (clamped by sample)
    paths = lane_map.sample(lane_k, local)  # [C, K, 2]
    # beyond a path's ends (the map stops, or a dead end): straight on along the end segment
    first_dir, last_dir = lane_map.end_directions()
    first_lane, last_lane = seq_arr[:, 0], seq_arr[np.arange(n_c), n_lanes - 1]
    before = np.minimum(u - off_arr[:, :1], 0.0)  # [C, K] <= 0
    path_end = off_arr[np.arange(n_c), n_lanes - 1] + lengths[last_lane]  # [C]
    after = np.maximum(u - path_end[:, None], 0.0)  # [C, K] >= 0
    paths += before[..., None] * first_dir[first_lane][:, None, :] + after[..., None] * last_dir[last_lane][:, None, :]
    # 3. drop every candidate within duplicate_m (at every checked point) of an earlier one
    # of the same agent, then keep each agent's first L: vectorised over the sorted owners
    owner_arr = np.asarray(owner)  # [C] ascending
    probe = paths[:, ::DUPLICATE_PROBE_STRIDE]  # [C, K', 2]
    dup = np.zeros(n_c, dtype=bool)
    for k in range(1, n_c):
        same = owner_arr[k:] == owner_arr[:-k]  # [C - k] pairs (c - k, c) of one agent
        if not same.any():
            break  # owners are sorted: no agent has more than k candidates
        d = probe[k:] - probe[:-k]
        close = (d * d).sum(-1).max(-1) <= cfg.duplicate_m ** 2  # [C - k]
        dup[k:] |= same & close
    keep = ~dup
    rank = np.cumsum(keep) - 1  # [C] rank among kept, made per agent below
    first = np.searchsorted(owner_arr, owner_arr, side="left")  # [C] first candidate of its agent
    rank = rank - np.concatenate([[0], np.cumsum(keep)])[first]
    keep &= rank < L
    out[owner_arr[keep], rank[keep]] = paths[keep]
    mask[owner_arr[keep], rank[keep]] = True
    return out, mask


def travel_headings(xy: np.ndarray, valid: np.ndarray, window: int, moving_m: float) -> np.ndarray:
    """Unit direction of travel [F, 2] from each track's displacement over its last
    ``window`` steps (xy [F, T, 2], valid [F, T]) or, where that is shorter than
    ``moving_m`` (stopping, waiting at a light), over its whole history; zero where even
    that is shorter (parked: any direction)."""
    recent = _displacement_heading(xy, valid, window, moving_m)
    whole = _displacement_heading(xy, valid, valid.shape[1], moving_m)
    known = (recent * recent).sum(-1) > 0.5
    return np.where(known[:, None], recent, whole)


def _displacement_heading(xy: np.ndarray, valid: np.ndarray, window: int, moving_m: float) -> np.ndarray:
    n, T = valid.shape
    steps = np.arange(T)
    last = np.where(valid, steps, -1).max(1)  # [F]
    early = np.where(valid & (steps >= (last - window)[:, None]), steps, T).min(1)
    rows = np.arange(n)
    ok = last >= 0
    last_c, early_c = np.maximum(last, 0), np.minimum(early, np.maximum(last, 0))
    d = np.where(ok[:, None], xy[rows, last_c] - xy[rows, early_c], 0.0)  # [F, 2]
    length = np.sqrt((d * d).sum(-1))
    return np.where((length >= moving_m)[:, None], d / np.maximum(length, 1e-9)[:, None], 0.0)
