"""Track every contoured Sunnybrook slice from its expert ED contour to ES and print the table.

    python scripts/sunnybrook_eval.py [--data ../shared/data/sunnybrook/SC-HF-I-1]
        [--config configs/lv-sunnybrook.yaml] [-o runs/sunnybrook] [--slices 2-10]
        [--classifier none|loo|even-odd] [--set KEY=VALUE ...]

Per slice K (images 20K+1 .. 20K+20) this does what these commands do:

    bemtrack track DICOM --config C --slice K --frames 18,19,0-7 -o OUT/sK-fwd \\
        --set template.contour_file=.../IM-0001-<20K+19>-icontour-manual.txt \\
        --set "fiducials=[[cx, cy]]" --no-overlays -q
    bemtrack track ... --frames 18-7 -o OUT/sK-bwd        (backward through the cycle)
    bemtrack evaluate OUT/sK-fwd --truth OUT/sK-truth.csv (expert ED+ES contours, frame = phase)

and then scores ES (mean contour distance and Hausdorff in mm, Dice), the ES/ED area ratio
(ours vs the experts') and the hold-still floor (expert ED contour scored against ES). "cal"
columns move every tracked contour outward by the offset measured on the start frame between
the tracked ED contour and the expert ED contour it started from (no ES information).
Writes OUT/table.md, OUT/table.csv and OUT/area.png.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from bemtrack_cli import cardiac, io, pipeline
from bemtrack_cli.config import load_config
from bemtrack_cli.core.evaluate import polygon_area

REPO = Path(__file__).resolve().parents[1]
FORWARD, BACKWARD = "18,19,0-7", "18-7"


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=REPO / ".." / "shared" / "data" / "sunnybrook" / "SC-HF-I-1")
    p.add_argument("--config", type=Path, default=REPO / "configs" / "lv-sunnybrook.yaml")
    p.add_argument("-o", "--output", type=Path, default=REPO / "runs" / "sunnybrook")
    p.add_argument("--slices", help="e.g. 3-7 or 2,4,6 (default: every slice with ED and ES contours)")
    p.add_argument("--classifier", choices=["none", "loo", "even-odd"], default="none",
                   help="none; loo = NN trained on the ED+ES contours of all other slices; "
                        "even-odd = trained on the other parity's slices")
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
    rows, curves, expert_areas, timings = [], {}, {}, {}
    classifiers: dict[tuple, Path] = {}
    started = time.perf_counter()
    for s in slices:
        ed_file = experts.endo_path(s, cardiac.ED_PHASE)
        ed = cardiac.read_expert_contour(ed_file)
        es = cardiac.read_expert_contour(experts.endo_path(s, cardiac.ES_PHASE))
        truth = cardiac.write_truth_csv(out / f"s{s}-truth.csv", {cardiac.ED_PHASE: ed, cardiac.ES_PHASE: es})
        slice_ov = overrides + cardiac.slice_overrides(ed_file)
        config = load_config(args.config, slice_ov)
        clf_path = None
        if args.classifier != "none":
            train = tuple(training_slices(args.classifier, s, available))
            if train not in classifiers:
                t0 = time.perf_counter()
                items = [(t, p, cardiac.read_expert_contour(experts.endo_path(t, p)))
                         for t in train for p in (cardiac.ED_PHASE, cardiac.ES_PHASE)]
                path = out / f"clf-{'-'.join(map(str, train))}.npz"
                report = cardiac.train_classifier_on_slices(config, dicom, items, path)
                timings.setdefault("train_s", []).append(time.perf_counter() - t0)
                print(f"classifier for slice {s}: trained on slices {list(train)}, "
                      f"{report['positives']} pos / {report['negatives']} neg, precision "
                      f"{report['precision']:.2f} recall {report['recall']:.2f}", file=sys.stderr)
                classifiers[train] = path
            clf_path = classifiers[train]
        hold = cardiac.hold_still(ed, es)
        row = {"slice": s, "images": f"{cardiac.image_number(s, 0)}-{cardiac.image_number(s, 19)}",
               "hold_mm": hold["mean_mm"], "hold_dice": hold["dice"]}
        for name, frames in (("fwd", FORWARD), ("bwd", BACKWARD)):
            run_dir = out / f"s{s}-{name}"
            t0 = time.perf_counter()
            summary = pipeline.run_track(dicom, config, run_dir, frames=frames, force=True,
                                         slice_index=s, overlays=False, overrides=slice_ov,
                                         classifier_path=clf_path)
            timings.setdefault("track_s", []).append(time.perf_counter() - t0)
            timings.setdefault("frame_ms", []).extend(np.asarray(summary.frame_seconds) * 1e3)
            raw = cardiac.score_es(run_dir, es, ed)
            cal = cardiac.score_es(run_dir, es, ed, calibrate=True)
            row.update({f"{name}_mm": raw["es_mean_mm"], f"{name}_hd": raw["es_hausdorff_mm"],
                        f"{name}_dice": raw["es_dice"], f"{name}_ratio": raw["ratio_ours"],
                        f"{name}_cal_mm": cal["es_mean_mm"], f"{name}_cal_hd": cal["es_hausdorff_mm"],
                        f"{name}_cal_dice": cal["es_dice"], f"{name}_cal_ratio": cal["ratio_ours"],
                        f"{name}_lost": raw["lost"], f"{name}_frames": raw["frames"]})
            row["ratio_experts"] = raw["ratio_experts"]
            if name == "fwd":
                curves[f"slice {s}"] = cardiac.run_areas(run_dir)
                expert_areas[f"slice {s}"] = {cardiac.ED_PHASE: abs(polygon_area(ed)),
                                              cardiac.ES_PHASE: abs(polygon_area(es))}
        rows.append(row)
    total = time.perf_counter() - started
    table = format_table(rows, args)
    print(table)
    print(f"\n{len(slices)} slices x 2 directions in {total:.1f} s; median "
          f"{np.median(timings['frame_ms']):.1f} ms/frame, {np.median(timings['track_s']):.2f} s per run"
          + (f"; classifier training {np.median(timings['train_s']):.1f} s each" if "train_s" in timings else ""))
    (out / "table.md").write_text(table + "\n")
    with io.CsvWriter(out / "table.csv", list(rows[0])) as writer:
        writer.write_rows([[r[k] for k in rows[0]] for r in rows])
    cardiac.plot_areas(out / "area.png", curves, expert_areas,
                       title="SC-HF-I-1 LV cavity area, forward 18,19,0..7 (stars: experts)")
    print(f"-> {out / 'table.md'}, {out / 'table.csv'}, {out / 'area.png'}")
    return 0


def format_table(rows, args) -> str:
    head = ("| slice | images | fwd ES mean mm | fwd HD mm | fwd Dice | bwd ES mean mm | bwd HD mm | "
            "bwd Dice | fwd cal mean mm | fwd cal HD mm | fwd cal Dice | area ratio fwd / cal / experts | "
            "hold-still mm | lost |")
    lines = [f"classifier: {args.classifier}; overrides: {args.overrides or 'none'}", "", head,
             "|" + "---|" * head.count("|")[:-1] if False else "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(
            f"| {r['slice']} | {r['images']} | {r['fwd_mm']:.2f} | {r['fwd_hd']:.2f} | {r['fwd_dice']:.3f} | "
            f"{r['bwd_mm']:.2f} | {r['bwd_hd']:.2f} | {r['bwd_dice']:.3f} | {r['fwd_cal_mm']:.2f} | "
            f"{r['fwd_cal_hd']:.2f} | {r['fwd_cal_dice']:.3f} | {r['fwd_ratio']:.3f} / "
            f"{r['fwd_cal_ratio']:.3f} / {r['ratio_experts']:.3f} | {r['hold_mm']:.2f} | "
            f"{r['fwd_lost'] + r['bwd_lost']} |")
    mid = [r for r in rows if 3 <= r["slice"] <= 7]
    for label, group in (("mean 3-7", mid), ("mean all", rows)):
        if group:
            m = {k: np.mean([r[k] for r in group]) for k in group[0] if isinstance(group[0][k], float)}
            lines.append(f"| {label} | | {m['fwd_mm']:.2f} | {m['fwd_hd']:.2f} | {m['fwd_dice']:.3f} | "
                         f"{m['bwd_mm']:.2f} | {m['bwd_hd']:.2f} | {m['bwd_dice']:.3f} | "
                         f"{m['fwd_cal_mm']:.2f} | {m['fwd_cal_hd']:.2f} | {m['fwd_cal_dice']:.3f} | | "
                         f"{m['hold_mm']:.2f} | |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
