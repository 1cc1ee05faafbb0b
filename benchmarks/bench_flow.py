"""Flow benchmark: the learned flow and the compact PWC-Net against OpenCV DIS.

(A benchmark, not a test.) Prints, as markdown tables:

1. end-point error (EPE, px) and angular error (AE, degrees) of ``learned`` (DIS
   refined by a network, :mod:`nudgeseg.perception.refine`), ``pwc`` and DIS
   (``ultrafast``, ``fast``, ``medium``) on held-out simulator pairs at 800x600 (scene
   seeds from ``HELDOUT_SEED_BASE``, disjoint from training) and on the Middlebury
   Hydrangea pair and the MPI-Sintel clean alley_1 and market_5 pairs of
   ../shared/data/flow;
2. quality of the uncertainty: sparsification (mean EPE of the pixels left after
   removing the most uncertain fraction) and AUSE, the area between that curve and the
   oracle's (pixels removed by their true EPE), for the networks' rho and for DIS's
   forward-backward rho; absolute (px) and relative (curves divided by the full EPE);
3. inference time per 800x600 pair and per 330x250 crop (the size of the loop's crop
   around a pile) on one thread, and each method's ratio to ``dis-ultrafast`` (the
   method's default DIS: flow and forward-backward rho) and to ``dis-level0`` (the DIS
   the loop runs on the nudges' crops, solved to full resolution).

Run with one thread on a shared machine:

    python benchmarks/bench_flow.py [--weights W.pt] [--heldout 24] [--threads 1]
"""

from __future__ import annotations

import nudgeseg  # noqa: F401  (before numpy: pins OpenBLAS's kernels, nudgeseg/_process.py)

# isort: split
import argparse
import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
FLOW_DIR = ROOT.parent / "shared" / "data" / "flow"
FRACTIONS = np.linspace(0.0, 0.95, 20)


@dataclass
class Pair:
    """One evaluation pair with ground truth."""

    name: str
    a: NDArray[np.uint8]
    b: NDArray[np.uint8]
    flow: NDArray[np.float32]
    valid: NDArray[np.bool_]


def real_pairs(folder: Path) -> list[Pair]:
    """Hydrangea 10 -> 11 and Sintel clean 0002 -> 0003 (the pair gt/frame_0002.flo is for)."""
    from nudgeseg.io import read_flo, read_image

    out = []
    h = folder / "Hydrangea"
    f = read_flo(h / "flow10.flo")
    ok = np.all(np.abs(f) < 1e9, axis=-1) & np.all(np.isfinite(f), axis=-1)
    out.append(
        Pair(
            "hydrangea",
            read_image(h / "frame10.png"),
            read_image(h / "frame11.png"),
            np.where(ok[..., None], f, 0).astype(np.float32),
            ok,
        )
    )
    for seq in ("sintel_clean_alley_1", "sintel_clean_market_5"):
        d = folder / seq
        f = read_flo(d / "gt" / "frame_0002.flo")
        inv = cv2.imread(str(d / "gt" / "invalid" / "frame_0002.png"), cv2.IMREAD_GRAYSCALE)
        ok = np.ones(f.shape[:2], bool) if inv is None else inv == 0
        out.append(
            Pair(
                seq.replace("sintel_clean_", "sintel_"),
                read_image(d / "frame_0002.png"),
                read_image(d / "frame_0003.png"),
                f.astype(np.float32),
                ok,
            )
        )
    return out


def heldout_pairs(n: int, cache: Path) -> list[Pair]:
    """``n`` simulator pairs at 800x600 from held-out scene seeds (cached in ``cache``)."""
    from nudgeseg.train.flow_data import HELDOUT_SEED_BASE, SimPairConfig, build_cache, load_cache

    cfg = SimPairConfig(render_sizes=((800, 600),), crop_size=None, pairs_per_scene=4)
    build_cache(cache, n, seed_base=HELDOUT_SEED_BASE, config=cfg, progress=True)
    data = load_cache(cache, limit=n)
    out = []
    for i in range(len(data)):
        p = data.pair(i)
        out.append(
            Pair(f"sim{int(data.scene_seed[i])}-{p.kind}", p.image0, p.image1, p.flow, p.valid)
        )
    return out


def epe_map(est: NDArray[np.float32], gt: NDArray[np.float32]) -> NDArray[np.float64]:
    """Per-pixel end-point error, px."""
    return np.linalg.norm(est.astype(np.float64) - gt, axis=-1)


def ae_map(est: NDArray[np.float32], gt: NDArray[np.float32]) -> NDArray[np.float64]:
    """Per-pixel angular error of (u, v, 1) vectors (Baker et al. 2011), degrees."""
    e, g = est.astype(np.float64), gt.astype(np.float64)
    num = e[..., 0] * g[..., 0] + e[..., 1] * g[..., 1] + 1.0
    den = np.sqrt((e**2).sum(-1) + 1.0) * np.sqrt((g**2).sum(-1) + 1.0)
    return np.degrees(np.arccos(np.clip(num / den, -1.0, 1.0)))


def sparsification(
    errors: NDArray[np.float64], order_key: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Mean error of the pixels left after removing the top fraction by ``order_key``."""
    order = np.argsort(-order_key, kind="stable")
    e = errors[order]
    n = e.size
    # mean of e[k:] for every k, via a reverse cumulative sum
    tail = np.cumsum(e[::-1])[::-1]
    out = []
    for f in FRACTIONS:
        k = min(int(round(f * n)), n - 1)
        out.append(tail[k] / (n - k))
    return np.asarray(out)


def ause(errors: NDArray[np.float64], uncertainty: NDArray[np.float64]) -> tuple[float, float]:
    """(absolute AUSE in px, relative AUSE) over :data:`FRACTIONS` (mean gap to oracle)."""
    curve = sparsification(errors, uncertainty)
    oracle = sparsification(errors, errors)
    gap = curve - oracle
    return float(np.trapezoid(gap, FRACTIONS)), float(np.trapezoid(gap / curve[0], FRACTIONS))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--weights", default=None, help="PWC-Net weights (default: shipped)")
    ap.add_argument(
        "--learned-weights", default=None, help="learned-flow weights (default: shipped)"
    )
    ap.add_argument("--heldout", type=int, default=24, help="held-out simulator pairs")
    ap.add_argument("--heldout-cache", default="/tmp/nudgeseg-flow-heldout")
    ap.add_argument("--data", default=str(FLOW_DIR), help="folder of the real pairs")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--timing-runs", type=int, default=15)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    from nudgeseg.perception.flow import DISConfig, DISFlow, FlowResult
    from nudgeseg.perception.pwc import PWCFlow
    from nudgeseg.perception.refine import LearnedFlow

    pwc = PWCFlow(args.weights)
    learned = LearnedFlow(args.learned_weights)
    methods: dict[str, PWCFlow | DISFlow | LearnedFlow] = {"learned": learned, "pwc": pwc}
    for preset in ("ultrafast", "fast", "medium"):
        methods[f"dis-{preset}"] = DISFlow(DISConfig(preset=preset))
    # The DIS the loop runs on the nudges' crops: ultrafast solved to level 0
    # (DISConfig.crop_finest_scale), here on the whole pair (without the large-motion
    # recovery, which only the crop path runs).
    methods["dis-level0"] = DISFlow(DISConfig(finest_scale=0))
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, {args.threads} thread(s); "
        f"torch {torch.__version__}, OpenCV {cv2.__version__}"
    )
    for name, est in (("learned", learned), ("pwc", pwc)):
        print(
            f"{name} weights: {est.weights} ({est.meta.get('steps')} steps, "
            f"{est.meta.get('minutes', 0):.1f} min)"
        )
    print()

    sim = heldout_pairs(args.heldout, Path(args.heldout_cache))
    groups = {"sim (held-out)": sim}
    for kind in ("camera", "nudge"):
        sub = [p for p in sim if p.name.endswith(kind)]
        if sub:
            groups[f"sim {kind} moves"] = sub
    for p in real_pairs(Path(args.data)):
        groups[p.name] = [p]

    # per group, per method: pooled per-pixel errors and uncertainties over valid pixels
    epe: dict[tuple[str, str], list[float]] = {}
    ae: dict[tuple[str, str], list[float]] = {}
    pooled: dict[tuple[str, str], tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]] = {}
    results: dict[tuple[str, int], FlowResult] = {}
    for g, pairs in groups.items():
        for m, est in methods.items():
            for p in pairs:
                key = (m, id(p))
                if key not in results:
                    results[key] = est.estimate_images(p.a, p.b)
                r = results[key]
                e = epe_map(r.flow, p.flow)[p.valid]
                epe.setdefault((g, m), []).append(float(e.mean()))
                ae.setdefault((g, m), []).append(float(ae_map(r.flow, p.flow)[p.valid].mean()))
                errs, uncs = pooled.setdefault((g, m), ([], []))
                errs.append(e)
                uncs.append(r.uncertainty.astype(np.float64)[p.valid])

    names = list(methods)
    print("## End-point error (px) / angular error (deg), mean over pairs of the per-pair mean")
    print("| pairs | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for g, pairs in groups.items():
        cells = [
            f"{statistics.mean(epe[g, m]):.3f} / {statistics.mean(ae[g, m]):.2f}" for m in names
        ]
        print(f"| {g} ({len(pairs)}) | " + " | ".join(cells) + " |")

    print("\n## Uncertainty: AUSE absolute (px) / relative, lower is better")
    print("(pwc: learned rho; dis-*: forward-backward rho; sim pairs pooled)")
    print("| pairs | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    curves = {}
    for g in groups:
        cells = []
        for m in names:
            errs, uncs = pooled[g, m]
            e, u = np.concatenate(errs), np.concatenate(uncs)
            a_abs, a_rel = ause(e, u)
            curves[g, m] = (sparsification(e, u), sparsification(e, e))
            cells.append(f"{a_abs:.3f} / {a_rel:.3f}")
        print(f"| {g} | " + " | ".join(cells) + " |")

    print("\n## Sparsification curves: mean EPE (px) left after removing a fraction")
    show = [0, 2, 5, 10, 15, 19]
    print("| pairs | method | " + " | ".join(f"{FRACTIONS[i]:.2f}" for i in show) + " |")
    print("|---|---|" + "---|" * len(show))
    for g in groups:
        for m in names:
            c, o = curves[g, m]
            print(f"| {g} | {m} | " + " | ".join(f"{c[i]:.3f}" for i in show) + " |")
            if m in ("learned", "pwc", "dis-ultrafast"):
                print(f"| {g} | oracle of {m} | " + " | ".join(f"{o[i]:.3f}" for i in show) + " |")

    p = groups["sim (held-out)"][0]
    crop = (slice(175, 425), slice(235, 565))  # 330 x 250, the loop's typical crop
    for label, (a, b) in (
        ("800x600 pair", (p.a, p.b)),
        ("330x250 crop", (np.ascontiguousarray(p.a[crop]), np.ascontiguousarray(p.b[crop]))),
    ):
        print(
            f"\n## Inference time per {label}, {args.threads} thread(s), median of "
            f"{args.timing_runs} (flow and uncertainty)"
        )
        times = {}
        for m, est in methods.items():
            est.estimate_images(a, b)
            ts = []
            for _ in range(args.timing_runs):
                t = time.perf_counter()
                est.estimate_images(a, b)
                ts.append(time.perf_counter() - t)
            times[m] = statistics.median(ts)
        for m, t in times.items():
            print(
                f"- {m}: {t * 1000:.1f} ms ({t / times['dis-ultrafast']:.2f}x dis-ultrafast, "
                f"{t / times['dis-level0']:.2f}x dis-level0)"
            )


if __name__ == "__main__":
    main()
