"""Track every contoured Sunnybrook slice from its expert ED contour to ES and print the table.

    python scripts/sunnybrook_eval.py [--data ../shared/data/sunnybrook/SC-HF-I-1]
        [--config configs/lv-sunnybrook.yaml] [-o runs/sunnybrook] [--slices 2-10]
        [--classifier none|loo|even-odd] [--clf-positives expert|edge]
        [--jobs 2] [--set KEY=VALUE ...]

Per slice K (images 20K+1 .. 20K+20) this does what these commands do:

    bemtrack track DICOM --config C --slice K --frames 18-7 -o OUT/sK-bwd \\
        --set template.contour_file=.../IM-0001-<20K+19>-icontour-manual.txt \\
        --set "fiducials=[[cx, cy]]" --no-overlays -q          (backward through the cycle)
    bemtrack track ... --frames 18,19,0-7 -o OUT/sK-fwd        (forward)
    bemtrack evaluate OUT/sK-bwd --truth OUT/sK-truth.csv      (expert ED+ES contours, frame = phase)

With the config's ``edges.offset: auto-points`` each run measures on its first frame (ED, 18)
how far outside the image edge the expert drew the contour, per template point (run.json
``edge_offset_px`` holds the median), and keeps it.
Scores at ES: mean symmetric contour distance and Hausdorff (mm), Dice, the ES/ED area ratio
(ours / the experts'), and the hold-still floor (expert ED contour scored against ES). Three
results per slice: backward, forward, and "fused" = the average of the two runs' ES contours
(same template, so point i is the same material point in both).

``--clf-positives edge`` trains the NN on the expert contours moved inwards by the
measured offset (onto the image edge the tracker uses) instead of the contours as drawn.

Writes OUT/table.md, OUT/table.csv and OUT/area.png.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from bemtrack_cli import cardiac, files, pipeline
from bemtrack_cli.config import load_config
from bemtrack_cli.core.evaluate import polygon_area

REPO = Path(__file__).resolve().parents[1]
DIRECTIONS = {"bwd": "18-7", "fwd": "18,19,0-7"}
RESULTS = ("bwd", "fwd", "fused")
NAMES = {"bwd": "backward 18,17..7", "fwd": "forward 18,19,0..7", "fused": "fused (mean of both)"}


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=REPO / ".." / "shared" / "data" / "sunnybrook" / "SC-HF-I-1")
    p.add_argument("--config", type=Path, default=REPO / "configs" / "lv-sunnybrook.yaml")
    p.add_argument("-o", "--output", type=Path, default=REPO / "runs" / "sunnybrook")
    p.add_argument("--slices", help="e.g. 3-7 or 2,4,6 (default: every slice with ED and ES contours)")
    p.add_argument("--classifier", choices=["none", "loo", "even-odd"], default="none",
                   help="none; loo = NN trained on the ED+ES contours of all other slices; "
                        "even-odd = trained on the other parity's slices")
    p.add_argument("--clf-positives", choices=["expert", "edge"], default="edge",
                   help="train on the expert contours as drawn, or moved inwards by the measured "
                        "edges.offset onto the image edge (default)")
    p.add_argument("--jobs", type=int, default=2, help="parallel runs (default 2)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    return p.parse_args(argv)


def slice_list(spec, available):
    if spec is None:
        return available
    out = []
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return [s for s in out if s in available]


def training_slices(mode, test, available):
    if mode == "loo":
        return [s for s in available if s != test]
    return [s for s in available if s % 2 != test % 2]


# --- one run (in a worker process) --------------------------------------------------------------

def _track(job):
    dicom, config_path, overrides, run_dir, frames, s, clf_path = job
    config = load_config(config_path, overrides)
    summary = pipeline.run_track(dicom, config, run_dir, frames=frames, force=True, slice_index=s,
                                 overlays=False, overrides=overrides, classifier_path=clf_path)
    return time.perf_counter(), summary.frame_seconds


def main(argv=None) -> int:
    args = parse_args(argv)
    experts = cardiac.find_expert_contours(args.data / "contours")
    dicom = args.data / "dicom"
    available = experts.slices()
    slices = slice_list(args.slices, available)
    out = args.output
    out.mkdir(parents=True, exist_ok=True)
    overrides = list(args.overrides)
    if args.classifier != "none":
        overrides += ["classifier.kind=nn"]
    started = time.perf_counter()
    slice_ov = {s: overrides + cardiac.slice_overrides(experts.endo_path(s, cardiac.ED_PHASE))
                for s in available}

    # classifiers (trained in this process, before the runs)
    classifiers: dict[tuple, Path] = {}
    clf_for: dict[int, Path | None] = {s: None for s in slices}
    train_s = []
    if args.classifier != "none":
        offsets = {}
        for s in slices:
            train = tuple(training_slices(args.classifier, s, available))
            if train not in classifiers:
                t0 = time.perf_counter()
                items = []
                for t in train:
                    cfg_t = load_config(args.config, slice_ov[t])
                    if args.clf_positives == "edge" and t not in offsets:
                        offsets[t] = cardiac.measure_edge_offset(cfg_t, dicom, t)
                    for p in (cardiac.ED_PHASE, cardiac.ES_PHASE):
                        c = cardiac.read_expert_contour(experts.endo_path(t, p))
                        items.append((t, p, cardiac.offset_contour(c, -offsets.get(t, 0.0))))
                path = out / f"clf-{args.clf_positives}-{'-'.join(map(str, train))}.npz"
                report = cardiac.train_classifier_on_slices(load_config(args.config, slice_ov[s]),
                                                            dicom, items, path)
                train_s.append(time.perf_counter() - t0)
                print(f"classifier for slice {s}: trained on slices {list(train)} ({args.clf_positives} "
                      f"positives), {report['positives']} pos / {report['negatives']} neg, held-out "
                      f"precision {report['precision']:.2f} recall {report['recall']:.2f}", file=sys.stderr)
                classifiers[train] = path
            clf_for[s] = classifiers[train]

    jobs = {(s, d): (dicom, args.config, slice_ov[s], out / f"s{s}-{d}", frames, s, clf_for[s])
            for s in slices for d, frames in DIRECTIONS.items()}
    t_runs = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        done = dict(zip(jobs, pool.map(_track, jobs.values())))
    runs_wall = time.perf_counter() - t_runs
    frame_ms = [t * 1e3 for _, ft in done.values() for t in ft]

    rows, curves, expert_areas = [], {}, {}
    for s in slices:
        ed = cardiac.read_expert_contour(experts.endo_path(s, cardiac.ED_PHASE))
        es = cardiac.read_expert_contour(experts.endo_path(s, cardiac.ES_PHASE))
        cardiac.write_truth_csv(out / f"s{s}-truth.csv", {cardiac.ED_PHASE: ed, cardiac.ES_PHASE: es})
        hold = cardiac.hold_still(ed, es)
        contours = {d: cardiac.run_contours(out / f"s{s}-{d}") for d in DIRECTIONS}
        offset = files.read_json(out / f"s{s}-bwd" / "run.json").get("edge_offset_px")
        scores = {d: cardiac.score_es(out / f"s{s}-{d}", es, ed) for d in DIRECTIONS}
        fused = cardiac.score_es(out / f"s{s}-bwd", es, ed,
                                 contours=cardiac.fuse_contours(contours["bwd"], contours["fwd"]))
        fused["lost"] = scores["bwd"]["lost"] + scores["fwd"]["lost"]
        scores["fused"] = fused
        row = {"slice": s, "images": f"{cardiac.image_number(s, 0)}-{cardiac.image_number(s, 19)}",
               "edge_offset_px": offset if offset is not None else float("nan"),
               "hold_mm": hold["mean_mm"], "hold_dice": hold["dice"],
               "ratio_experts": scores["bwd"]["ratio_experts"]}
        for d, sc in scores.items():
            row.update({f"{d}_mm": sc["es_mean_mm"], f"{d}_hd": sc["es_hausdorff_mm"],
                        f"{d}_dice": sc["es_dice"], f"{d}_ratio": sc["ratio_ours"],
                        f"{d}_ed_mm": sc["ed_mean_mm"], f"{d}_lost": sc["lost"]})
        rows.append(row)
        curves[f"slice {s}"] = cardiac.run_areas(out / f"s{s}-bwd")
        expert_areas[f"slice {s}"] = {cardiac.ED_PHASE: abs(polygon_area(ed)),
                                      cardiac.ES_PHASE: abs(polygon_area(es))}
    total = time.perf_counter() - started
    timing = (f"{len(slices)} slices x 2 directions in {total:.1f} s ({runs_wall:.1f} s of tracking "
              f"on {args.jobs} processes); median {np.median(frame_ms):.1f} ms/frame"
              + (f"; classifier training {np.median(train_s):.1f} s each" if train_s else ""))
    table = format_table(rows, args) + "\n\n" + timing
    print(table)
    (out / "table.md").write_text(table + "\n")
    with files.CsvWriter(out / "table.csv", list(rows[0])) as writer:
        writer.write_rows([[r[k] for k in rows[0]] for r in rows])
    cardiac.plot_areas(out / "area.png", curves, expert_areas,
                       title="SC-HF-I-1 LV cavity area, backward 18,17..7 (stars: experts)")
    print(f"-> {out / 'table.md'}, {out / 'table.csv'}, {out / 'area.png'}")
    return 0


def format_table(rows, args) -> str:
    head = ("| slice | images | direction | ES mean mm | HD mm | Dice | area ratio ours / experts | "
            "hold-still mm | lost |")
    options = [f"classifier: {args.classifier}"
               + (f" ({args.clf_positives} positives)" if args.classifier != "none" else ""),
               f"overrides: {args.overrides or 'none'}"]
    lines = ["; ".join(options), ""]
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for d in RESULTS:
        for r in rows:
            flag = "" if r[f"{d}_mm"] < r["hold_mm"] else " (not better than hold-still)"
            lines.append(f"| {r['slice']} | {r['images']} | {d} | {r[f'{d}_mm']:.2f} | {r[f'{d}_hd']:.2f} | "
                         f"{r[f'{d}_dice']:.3f} | {r[f'{d}_ratio']:.3f} / {r['ratio_experts']:.3f} | "
                         f"{r['hold_mm']:.2f}{flag} | {r[f'{d}_lost']} |")
        for label, group in (("mean 3-7", [r for r in rows if 3 <= r["slice"] <= 7]), ("mean all", rows)):
            if group:
                def m(k, group=group):
                    return np.mean([r[k] for r in group])
                lines.append(f"| **{label}** | | {d} | **{m(f'{d}_mm'):.2f}** | {m(f'{d}_hd'):.2f} | "
                             f"**{m(f'{d}_dice'):.3f}** | | {m('hold_mm'):.2f} | |")
    lines += ["", "first-frame edge offset (run.json edge_offset_px, backward run), px: "
              + ", ".join(f"slice {r['slice']}: {r['edge_offset_px']:.2f}" for r in rows),
              "ED fit (frame 18) vs the expert ED contour, mean mm (bwd): "
              + ", ".join(f"{r['slice']}: {r['bwd_ed_mm']:.2f}" for r in rows)]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
