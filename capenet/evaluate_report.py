"""The page and pictures of ``make eval``, written from its measurements alone: the results
section of ``docs/evaluation.md`` and ``docs/images/posedep.png`` from ``eval/report.json``
(what :mod:`capenet.evaluate` measures and writes), so the docs can be re-rendered without
measuring again:

    python -m capenet.evaluate_report [--report eval/report.json] [--doc docs/evaluation.md] [--no-pictures]

The pictures of decoded meshes (``side_by_side.png``, ``evaluation.png``, ``samples.png``,
``dynamics.png``) need the bundle and the data: :mod:`capenet.evaluate_pictures` renders them
while measuring and records in the report (``pictures``) where they are and what they showed;
this page links them with their captions.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"

#: the targets of the model (docs/evaluation.md): CAPE's clothing-vertex auto-encoding error this
#: fraction below PCA's; its pose-dependence error this fraction below the rigid baseline's from
#: POSEDEP_FROM frames' distance on; label adherence and raw inside fraction bounds
TARGETS = {"ae_below_pca": 0.15, "posedep_below_rigid": 0.30, "posedep_from_frames": 10, "label_adherence": 0.97,
           "inside_raw": 0.01, "posedep_below_rigid_from": 3, "style_share": 0.7, "folds_share": 0.7}


def posedep_from(report: dict, frames: int = TARGETS["posedep_from_frames"],
                 keys=("cape", "rigid", "cape_anchored")) -> dict | None:
    """Mean garment-vertex pose-dependence error (mm) over offsets ≥ ``frames`` from the encoded
    frame, for ``keys`` (CAPE, rigid, CAPE anchored); None where the sequences are too short."""
    return mean_from(report["posedep_garment_by_offset_mm"], frames, keys)


def mean_from(by: dict, frames: int, keys) -> dict | None:
    """{key: the mean of ``by[key]`` over the offsets ``by["offset_frames"]`` ≥ ``frames``}; None
    where there are none."""
    sel = [i for i, o in enumerate(by["offset_frames"]) if o >= frames]
    if not sel:
        return None
    return {k: float(np.mean([by[k][i] for i in sel])) for k in keys}


def below_rigid_at_every(by: dict, key: str, share: float, frames: int) -> bool | None:
    """Whether ``by[key]`` is at most (1 − ``share``) × rigid at every offset ≥ ``frames`` (strictly
    below it for ``share`` 0); None where there are no such offsets."""
    sel = [i for i, o in enumerate(by["offset_frames"]) if o >= frames]
    if not sel:
        return None
    if share == 0:
        return all(by[key][i] < by["rigid"][i] for i in sel)
    return all(by[key][i] <= (1 - share) * by["rigid"][i] for i in sel)


def checks(report: dict) -> dict:
    """The paper's comparisons and the model's targets (:data:`TARGETS`), as booleans."""
    c = report["cape"]
    key = "ae_clothing_mm" if c.get("ae_clothing_mm") is not None else "ae_mean_mm"
    out = {"cape_below_pca": c[key] < report["pca"][key],
           "cape_below_rigid": c["posedep_mean_mm"] < report["rigid"]["posedep_mean_mm"],
           "cape_anchored_below_rigid": c["posedep_anchored_mean_mm"] < report["rigid"]["posedep_mean_mm"],
           "cape_15pct_below_pca_on_clothing": c[key] <= (1 - TARGETS["ae_below_pca"]) * report["pca"][key]}
    if "coma" in report:
        out["cape_below_coma"] = c[key] < report["coma"][key]
    far = posedep_from(report)
    if far:
        out["posedep_30pct_below_rigid_from_10_frames"] = far["cape"] <= (1 - TARGETS["posedep_below_rigid"]) * far["rigid"]
    if "label_adherence" in report:
        out["label_adherence_97pct"] = report["label_adherence"]["model"]["overall"] >= TARGETS["label_adherence"]
    if "inside_raw_fraction" in report.get("samples", {}):
        out["inside_raw_at_most_1pct"] = report["samples"]["inside_raw_fraction"] <= TARGETS["inside_raw"]
    by = report.get("posedep_garment_by_offset_mm")
    if by:
        near = below_rigid_at_every(by, "cape", 0.0, TARGETS["posedep_below_rigid_from"])
        if near is not None:
            out["posedep_below_rigid_at_every_offset_from_3"] = near
        ten = below_rigid_at_every(by, "cape", TARGETS["posedep_below_rigid"], TARGETS["posedep_from_frames"])
        if ten is not None:
            out["posedep_30pct_below_rigid_at_every_offset_from_10"] = ten
    if "style" in report:
        out["style_samples_70pct_of_data_spread"] = report["style"]["ratio"] >= TARGETS["style_share"]
    if "folds" in report:
        f = report["folds"]
        out["folds_samples_70pct_of_simulator"] = f["samples"] >= TARGETS["folds_share"] * f["simulator"]
        out["folds_reconstruction_70pct_of_simulator"] = f["reconstruction"] >= TARGETS["folds_share"] * f["simulator"]
    return out


#: what each check says on the page
SAID = {"cape_below_pca": "CAPE's auto-encoding error (clothing vertices) is below PCA's",
        "cape_15pct_below_pca_on_clothing": "CAPE's auto-encoding error (clothing vertices) is at least 15 % below PCA's",
        "cape_below_coma": "CAPE's auto-encoding error (clothing vertices) is below the CoMA-style autoencoder's",
        "cape_below_rigid": "CAPE decoded from each pose is below the rigid baseline (all vertices)",
        "cape_anchored_below_rigid": "CAPE anchored is below the rigid baseline (all vertices)",
        "posedep_30pct_below_rigid_from_10_frames": "CAPE decoded from each pose is at least 30 % below rigid on garment vertices, from 10 frames' distance on",
        "label_adherence_97pct": "the outfit label decides the garment in at least 97 % of samples",
        "inside_raw_at_most_1pct": "at most 1 % of clothing vertices of raw samples more than 1 mm inside the body",
        "posedep_below_rigid_at_every_offset_from_3": "CAPE decoded from each frame is below rigid at every distance ≥ 3 frames (garment vertices)",
        "posedep_30pct_below_rigid_at_every_offset_from_10": "... and at least 30 % below it at every distance ≥ 10 frames",
        "style_samples_70pct_of_data_spread": "prior samples spread at least 70 % as much as the data's garments",
        "folds_samples_70pct_of_simulator": "samples keep at least 70 % of the simulator's folds",
        "folds_reconstruction_70pct_of_simulator": "reconstructions keep at least 70 % of the simulator's folds"}


def _caption_samples(report: dict, shown: dict) -> str:
    return ("The style code at work: one test pose, one outfit per row, five codes z ~ N(0, I) per row, "
            "from tight to loose (of 40 codes, evenly spaced ranks of the mean garment displacement, in the "
            f"label; spread across codes {report['samples']['spread_mm']:.1f} mm per vertex).")


def _caption_dynamics(report: dict, shown: dict) -> str:
    return (f"The same held-out motion ({shown['sequence']}) as simulated, and decoded at Dynamics 1 and 0 "
            "from its middle frame's code: the Dynamics 1 cloth coloured by what the motion window adds "
            f"(white 0 → red ≥ 20 mm; on average {shown['dynamic_part_mm']:.1f} mm on the garment, "
            f"at most {shown['dynamic_part_max_mm']:.0f} mm), the simulator's and the Dynamics 0 cloth plain.")


#: the pictures of decoded meshes in the order the page shows them: (name in the report's
#: ``pictures``, caption from the report and what the picture showed)
PICTURES = (
    ("side_by_side", lambda report, shown: (
        "Held-out test motions (motion types never trained on): rows alternate the simulator and CAPE. "
        "CAPE decodes every frame from the middle frame's code and that frame's pose; its cloth is "
        "coloured by the per-vertex error (white 0 → red ≥ 20 mm). Labels: frames from the encoded one.")),
    ("evaluation", lambda report, shown: "Rows: test frames; columns: ground truth, reconstruction, two samples; "
                                         "posed with the body's skinning."),
    ("samples", _caption_samples),
    ("dynamics", _caption_dynamics),
)


def plot_posedep(report: dict, out_png: str) -> None:
    """Garment-vertex error against the number of frames between a decoded frame and the encoded
    one, for CAPE, CAPE anchored and the rigid baseline (``posedep_garment_by_offset_mm``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = report["posedep_garment_by_offset_mm"]
    fig, ax = plt.subplots(figsize=(9.5, 3.6))
    for key, label, style in (("rigid", "rigid: encoded frame reused", "k--"), ("cape", "CAPE: decoded with each pose", "C0-"),
                              ("cape_anchored", "CAPE anchored", "C1-")):
        ax.plot(by["offset_frames"], by[key], style, label=label)
    nf = report.get("noise_floor")
    if nf:
        b = nf["by_offset_mm"]
        ax.plot(b["offset_frames"], b["simulator_repeat"], "C2:", label=f"simulator run again ({nf['sequences']} sequences)")
        ax.plot(b["offset_frames"], b["simulator_repeat_anchored"], "C2-.", label="simulator run again, anchored")
    ax.set_xlabel("frames from the encoded frame (30 fps)")
    ax.set_ylabel("garment-vertex error (mm)")
    ax.set_title(f"pose dependence on {report['posedep_sequences']} test sequences")
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    fig.tight_layout()
    os.makedirs(os.path.dirname(out_png), exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)


def _num(v) -> str:
    return "–" if v is None else f"{v:.2f}"


def _ae_row(name: str, x: dict) -> str:
    return (f"| {name} | **{_num(x.get('ae_clothing_mm'))}** | {x['ae_mean_mm']:.2f} ± {x['ae_sd_mm']:.2f} | "
            f"{x['ae_median_mm']:.2f} | {_num(x.get('ae_covered_mm'))} | {_num(x.get('ae_bare_mm'))} |")


def autoencoding_lines(report: dict) -> list[str]:
    """What was evaluated, and the auto-encoding table (PCA, CoMA-style, CAPE, CAPE at Dynamics 0)."""
    sp = report.get("splits", {})  # in the order of the dataset's phases (the JSON's keys are sorted)
    split_txt = ", ".join(f"{ph} {sp[ph]['frames']:,} frames / {sp[ph]['sequences']} sequences"
                          + (f" and {sp[ph]['repeats']['sequences']} repeats" if sp[ph].get("repeats") else "")
                          for ph in ("train", "val", "test") if ph in sp)
    lines = [f"`make eval` on `{report['data']}` ({split_txt or str(report['test_frames']) + ' test frames'}), "
             f"bundle `{report['bundle']}`; only the test split is evaluated. Per-vertex Euclidean error in millimetres.", "",
             f"**Clothing vertices** ({report.get('clothing_vertices', 0):,}: "
             + ("the set the dataset names, as the official code measures" if report.get("clothing_source") == "dataset" else
                "every vertex some garment of the data covers, the analogue of the official code's 3,627 SMPL vertices")
             + ") are the headline; all vertices (bare skin included, where "
             "every method is near zero) and the split between the vertices the test garments cover and the bare ones come second.", "",
             "| method | clothing vertices | all vertices (mean ± sd) | median | covered | bare |", "|---|---|---|---|---|---|",
             _ae_row(f"PCA (latent {report.get('latent_size', '')})", report["pca"])]
    if report.get("coma"):
        lines.append(_ae_row("CoMA-style autoencoder (unconditioned)", report["coma"]))
    lines.append(_ae_row("**CAPE**", report["cape"]))
    if report.get("dynamics_zero"):
        lines.append(_ae_row("CAPE at Dynamics 0 (its pose-only part)", report["dynamics_zero"]))
    return lines + [""] + pca_ladder_lines(report)


def pca_ladder_lines(report: dict) -> list[str]:
    """How large a linear code the auto-encoding target asks for: PCA's clothing-vertex error at
    larger latent sizes (``pca_by_latent``), the size at which it meets the target, and the size
    CAPE's error is worth."""
    lad = report.get("pca_by_latent")
    key = "ae_clothing_mm"
    if not lad or report["pca"].get(key) is None:
        return []
    from .evaluate import equivalent_latent

    nz = report.get("latent_size", lad["latent"][0])
    goal = (1 - TARGETS["ae_below_pca"]) * report["pca"][key]
    rungs = ", ".join(f"{k}: {e:.2f}" for k, e in zip(lad["latent"], lad["ae_clothing_mm"]))

    def size(mm):
        k = equivalent_latent(lad, mm)
        return f"about {k:.0f}" if k is not None else f"more than {lad['latent'][-1]}" if mm < lad["ae_clothing_mm"][-1] else f"under {lad['latent'][0]}"

    return [f"PCA with a larger code (clothing vertices, mm; latent {rungs}): the auto-encoding target, {goal:.2f} mm "
            f"({TARGETS['ae_below_pca'] * 100:.0f} % below PCA at latent {nz}), is what a linear code of {size(goal)} dimensions "
            f"reaches; CAPE's {report['cape'][key]:.2f} mm, from its {nz} and the pose, is worth {size(report['cape'][key])}.", ""]


def posedep_lines(report: dict) -> list[str]:
    """The pose-dependence table: rigid, CAPE, CAPE anchored (and CAPE at Dynamics 0)."""
    c, r, z0 = report["cape"], report["rigid"], report.get("dynamics_zero")
    lines = ["Pose dependence (supplementary S3.2): one frame per test sequence (the middle one) encoded, every frame "
             f"of the sequence decoded from that code and its own pose ({report['posedep_sequences']} sequences). "
             "*Anchored* adds CAPE's predicted pose-dependent change (decoded frame minus decoded encoded frame) to the "
             "encoded frame's true displacements, the way an existing garment is re-posed.", "",
             "| method | all vertices (mm) | garment vertices (mm) | garment, ≥ 10 frames away (mm) |", "|---|---|---|---|"]
    far = posedep_from(report) or {}
    lines += [f"| rigid: that frame's displacements reused on every frame | {r['posedep_mean_mm']:.2f} | {r['posedep_garment_mm']:.2f} | {_num(far.get('rigid'))} |",
              f"| CAPE: decoded with each frame's pose | {c['posedep_mean_mm']:.2f} | {c['posedep_garment_mm']:.2f} | {_num(far.get('cape'))} |",
              f"| CAPE anchored: that frame + CAPE's pose-dependent change | {c['posedep_anchored_mean_mm']:.2f} | "
              f"{c['posedep_anchored_garment_mm']:.2f} | {_num(far.get('cape_anchored'))} |"]
    if z0 and "posedep_mean_mm" in z0:
        far0 = (posedep_from(report, keys=("dynamics_zero",)) or {}).get("dynamics_zero")
        lines.append(f"| CAPE at Dynamics 0: decoded with each frame's pose, no motion | {z0['posedep_mean_mm']:.2f} | "
                     f"{z0['posedep_garment_mm']:.2f} | {_num(far0)} |")
    return lines + [""]


def noise_floor_lines(report: dict) -> list[str]:
    """The simulator against itself (``noise_floor``): what the pose-dependence targets ask of a
    model, asked of another simulation of the same motion and garment."""
    nf = report.get("noise_floor")
    if not nf:
        return []
    g, b = nf["garment_mm"], nf["by_offset_mm"]
    off = np.asarray(b["offset_frames"])
    far = mean_from(b, TARGETS["posedep_from_frames"], g)
    at = lambda k, o: b[k][int(np.flatnonzero(off == o)[0])] if (off == o).any() else None  # noqa: E731
    below = lambda k: 1 - far[k] / far["rigid"]  # noqa: E731
    lines = [f"The simulator against itself (the noise floor): each of {nf['sequences']} of the {nf['of_sequences']} test "
             f"sequences was simulated a second time, the same motion and garment with the cloth {100 * nf['mass_change']:g} % "
             "heavier (docs/training-data.md), and that second run is scored as a prediction of the first, like CAPE: "
             "as it is, and anchored (the encoded frame plus the second run's change from it). What it misses is the "
             "solver's own path (contact, fold choice), which no prediction from the motion can know. Garment vertices, "
             "these sequences only:", "",
             "| prediction | all frames (mm) | 3 frames away | 10 frames away | ≥ 10 frames away | below rigid from 10 frames |",
             "|---|---|---|---|---|---|"]
    names = {"rigid": "rigid", "cape": "CAPE", "cape_anchored": "CAPE anchored", "dynamics_zero": "CAPE at Dynamics 0",
             "simulator_repeat": "the simulator run again", "simulator_repeat_anchored": "the simulator run again, anchored"}
    for k, name in names.items():
        if k in g:
            lines.append(f"| {name} | {g[k]:.2f} | {_num(at(k, 3))} | {_num(at(k, 10))} | {far[k]:.2f} | "
                         + ("–" if k == "rigid" else f"{100 * below(k):.0f} %") + " |")
    sp = nf.get("same_pose_garment_mm")

    def below_from(k):  # the distance from which k is below rigid at every distance
        under = [b[k][i] < b["rigid"][i] for i in range(len(off))]
        i = len(under)
        while i > 0 and under[i - 1]:
            i -= 1
        return f"from {off[i]} frames on" if i < len(off) else "at no distance"

    ten = below_rigid_at_every(b, "simulator_repeat", TARGETS["posedep_below_rigid"], TARGETS["posedep_from_frames"])
    near = below_rigid_at_every(b, "simulator_repeat", 0.0, TARGETS["posedep_below_rigid_from"])
    lines += ["", f"So another simulation of the same motion is {100 * below('simulator_repeat'):.0f} % below rigid from 10 "
              f"frames on ({'at least' if ten else 'not at least'} "
              f"30 % at every distance ≥ 10) and {'below' if near else 'not below'} it at every "
              f"distance ≥ 3 (below it {below_from('simulator_repeat')}); anchored, {100 * below('simulator_repeat_anchored'):.0f} % "
              f"(below rigid {below_from('simulator_repeat_anchored')}). CAPE: {100 * below('cape'):.0f} % "
              f"(below rigid {below_from('cape')})."
              + (f" On the {nf['same_pose_frames']} frames that revisit a pose: CAPE {sp['cape']:.2f} mm, the simulator run "
                 f"again {sp['simulator_repeat']:.2f} mm." if sp else ""), ""]
    return lines


def motion_style_folds_lines(report: dict) -> list[str]:
    """Same-pose frames (motion models), folds and style, where the report has them."""
    lines = []
    sp = report.get("same_pose_pairs")
    if sp and "dynamics_zero_garment_mm" in sp:
        lines += [f"Same-pose frames ({sp['frames']} test frames that revisit a pose of their sequence, {sp['rule']}): "
                  f"garment error {sp['cape_garment_mm']:.2f} mm with the motion window against "
                  f"{sp['dynamics_zero_garment_mm']:.2f} mm at Dynamics 0 (decoded from the middle frame's code).", ""]
    sp = report.get("speed_pairs")
    if sp:
        lines += [f"Speed replays ({sp['replays']} test sequences replayed at another speed, {sp['pairs']} frame pairs "
                  f"showing the same pose at two speeds, decoded from the sequence's middle frame's code): the simulator's "
                  f"cloth differs between the two by {sp['simulator_mm']:.2f} mm per garment vertex, the model's by "
                  f"{sp['cape_mm']:.2f} mm; the model's difference misses the simulator's by {sp['cape_error_mm']:.2f} mm, "
                  f"against {sp['dynamics_zero_error_mm']:.2f} mm at Dynamics 0 (no difference): "
                  f"{100 * sp['explained']:.1f} % of it explained."
                  + (f" Is that difference a function of the motion at all? Per-vertex linear maps of each vertex's own "
                     f"difference in velocity and acceleration (the bare body's, in the vertex's frame, low-passed at "
                     f"{', '.join(f'{x:g}' for x in sp['kinematic_taus_s'])} s; pulled towards one map per body part), fitted on "
                     f"half of every replay's pairs, explain {100 * sp['kinematic_r2']:.1f} % of the simulator's difference on the "
                     f"other half" + (f" (best ridge {sp['kinematic_ridge']:g})." if sp.get("kinematic_ridge") is not None
                                      else ": at no ridge strength does a map predict it better than none.")
                     if "kinematic_r2" in sp else ""), ""]
    fo, st = report.get("folds"), report.get("style")
    if fo:
        lines += [f"Folds ({fo['measure']}): simulator {fo['simulator']:.3f}, reconstructions {fo['reconstruction']:.3f} "
                  f"({100 * fo['reconstruction'] / fo['simulator']:.0f} %), samples {fo['samples']:.3f} "
                  f"({100 * fo['samples'] / fo['simulator']:.0f} %).", ""]
    for key, title, what in (("folded_over", "Folded over", "a blade out of a crease"),
                             ("past_middle", "Past the middle of a gap", "the armpit fin")):
        q = report.get(key)
        if q:
            lines += [f"{title} ({q['measure']}; {what}, docs/training-data.md): simulator "
                      f"{100 * q['simulator']:.3f} %, reconstructions {100 * q['reconstruction']:.3f} %, "
                      f"samples {100 * q['samples']:.3f} %.", ""]
    if st:
        lines += [f"Style (at {st['frames']} test poses): the sd across {st['n_samples']} prior samples is "
                  f"{st['samples_sd_mm']:.2f} mm; across the data's garments of the same outfit at the nearest poses "
                  f"{st['data_sd_mm']:.2f} mm ({100 * st['ratio']:.0f} %; mean over garment vertices of the per-vertex sd).", ""]
    return lines


def samples_lines(report: dict) -> list[str]:
    """Samples: their spread and how many garment vertices they push inside the body."""
    smp = report["samples"]
    line = (f"Samples (random z, {smp['n_samples']} per pose): spread across samples {smp['spread_mm']:.2f} mm (mean per-vertex "
            f"standard deviation); {100 * smp['inside_fraction']:.2f} % of garment vertices more than "
            f"{smp['inside_threshold_mm']:.0f} mm inside the body.")
    if "inside_raw_fraction" in smp:
        line += (f" Raw network output over {smp['inside_raw_samples']} samples (z ~ N(0, I), each outfit, before Keep "
                 f"Outside): {100 * smp['inside_raw_fraction']:.2f} % of clothing vertices more than 1 mm inside.")
    return [line, ""]


def adherence_lines(report: dict) -> list[str]:
    """Label adherence: the table of samples and ground truth that follow their outfit label."""
    la = report.get("label_adherence")
    if not la:
        return []
    names = la.get("outfits") or list(la["model"]["per_outfit"])  # the bundle's order
    lines = [f"Label adherence ({la['seeds']} seeds × {len(names)} outfits, z ~ N(0, I), on test poses): a sample follows "
             f"its label when its forearms ({la['region_vertices']['forearms']} vertices) are clothed exactly for long sleeves "
             f"and its shins ({la['region_vertices']['shins']}) exactly for long legs (clothed: more than half the region's "
             f"vertices displaced by more than {la['clothed_threshold_mm']:.0f} mm).", "",
             "| | all | " + " | ".join(names) + " |", "|---" * (len(names) + 2) + "|"]
    for who, key in (("CAPE samples", "model"), ("ground truth (test frames)", "ground_truth")):
        d = la[key]
        lines.append(f"| {who} | {100 * d['overall']:.1f} % | " + " | ".join(
            f"{100 * d['per_outfit'][n]:.1f} %" if n in d["per_outfit"] else "–" for n in names) + " |")
    return lines + [""]


def checks_lines(report: dict) -> list[str]:
    """The paper's claims and the model's targets, each met or not (:func:`checks`)."""
    return (["Against the paper's claims and the model's targets:", ""]
            + [f"- {SAID.get(k, k)}: **{'yes' if v else 'no'}**" for k, v in checks(report).items()] + [""])


def _link(png: str, doc_path: str) -> str:
    return os.path.relpath(png, os.path.dirname(doc_path))


def posedep_picture_lines(posedep_png: str | None, doc_path: str) -> list[str]:
    if not posedep_png:
        return []
    return [f"![pose dependence]({_link(posedep_png, doc_path)})", "",
            "*Error on the garment vertices against the distance in frames from the encoded frame: the rigid copy is "
            "exact at the encoded frame and drifts as the pose moves away; CAPE pays its auto-encoding error there "
            "and follows the pose. Green (where the test split has repeats): the same motion simulated again, as a "
            "prediction of the first run, and anchored like CAPE: the solver's own path noise, the floor under any "
            "prediction from the motion.*", ""]


def mesh_picture_lines(report: dict, doc_path: str) -> list[str]:
    """The pictures of decoded meshes the measuring run rendered (the report's ``pictures``:
    each its ``png``, relative to the repository, and what it showed), with their captions."""
    shown_all = report.get("pictures") or {}
    lines = []
    for name, caption in PICTURES:
        shown = shown_all.get(name)
        if shown is None:
            continue
        png = os.path.join(ROOT, shown["png"])
        lines += [f"![{os.path.splitext(os.path.basename(png))[0]}]({_link(png, doc_path)})", "",
                  f"*{caption(report, shown)}*", ""]
    return lines


def results_block(report: dict, doc_path: str, posedep_png: str | None = None, mesh_pictures: bool = True) -> str:
    """The results block of ``docs/evaluation.md`` (the markers included), from ``report``."""
    lines = [BEGIN, ""] + autoencoding_lines(report) + posedep_lines(report) + noise_floor_lines(report)
    lines += motion_style_folds_lines(report)
    lines += posedep_picture_lines(posedep_png, doc_path) + samples_lines(report) + adherence_lines(report)
    lines += checks_lines(report) + (mesh_picture_lines(report, doc_path) if mesh_pictures else []) + [END]
    return "\n".join(lines)


def write_doc(report: dict, doc_path: str, posedep_png: str | None = None, mesh_pictures: bool = True) -> None:
    """Put the results block (:func:`results_block`) between the markers of ``doc_path``
    (a new page, or appended, where it has none)."""
    block = results_block(report, doc_path, posedep_png, mesh_pictures)
    text = open(doc_path).read() if os.path.isfile(doc_path) else "# Evaluation\n\n" + BEGIN + "\n" + END + "\n"
    if BEGIN in text and END in text:
        a, b = text.index(BEGIN), text.index(END) + len(END)
        text = text[:a] + block + text[b:]
    else:
        text += "\n" + block + "\n"
    with open(doc_path, "w") as fh:
        fh.write(text)


def render(report: dict, doc_path: str, pictures: bool = True) -> None:
    """The page from ``report``; with ``pictures`` also ``images/posedep.png`` beside it, drawn
    anew, and the links to the pictures of decoded meshes."""
    posedep_png = None
    if pictures:
        posedep_png = os.path.join(os.path.dirname(doc_path), "images", "posedep.png")
        plot_posedep(report, posedep_png)
    write_doc(report, doc_path, posedep_png, mesh_pictures=pictures)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", default=os.path.join(ROOT, "eval", "report.json"))
    ap.add_argument("--doc", default=os.path.join(ROOT, "docs", "evaluation.md"))
    ap.add_argument("--no-pictures", action="store_true", help="the numbers alone: no posedep.png, no picture linked")
    a = ap.parse_args(argv)
    with open(a.report) as fh:
        report = json.load(fh)
    render(report, a.doc, pictures=not a.no_pictures)
    print(f"wrote {a.doc} from {a.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
