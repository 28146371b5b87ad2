"""Which sequences of a raw release train and which test: the official protocol, a seeded split or
the user's test lists, always by sequence, never by frame.

* ``split="official"`` (the default): the official train/test protocol of
  :mod:`capenet.data.cape.protocol`: per gender its subjects, its test motions (the same for every
  subject), the two-trial rule of the subjects captured twice, and the motions it excludes
  (``running_on_the_spot``, ``jumping_jacks``). Folders it does not use are left out and listed in
  ``meta.json["skipped"]``.
* ``split="random"``: a deterministic seeded split (each id ranked by SHA-256 of
  ``"<seed>:<id>"``; the first ``round(test_fraction × n)`` go to test), whatever the listing order.
* ``test_sequences`` (glob patterns matched against the id, the folder name or the motion name)
  or ``test_subjects``: the test set as given.

``gender`` (``male``, ``female``, ``all``) keeps the subjects of that gender, read from
``misc/subj_genders.pkl``, else from the official subject lists; default ``male`` with the
official split (as the official packing script, one dataset per gender), ``all`` otherwise.
"""
from __future__ import annotations

import fnmatch
import hashlib
import os
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence as Seq

from .common import csv_list, fail
from .protocol import GENDERS, OFFICIAL_EXCLUDED_MOTIONS, OFFICIAL_SOURCE, OFFICIAL_SUBJECTS, load_subject_genders, \
    official_gender, official_phase
from .release import DROP_FRAMES, MISC_GENDERS, RawSequence, outfit_summary, scan_raw, skipped_outfits

__all__ = ["SPLITS", "RawPlan", "split_sequences", "plan_raw"]


def split_sequences(names: Seq[str], test_sequences=None, test_subjects=None, test_fraction: float = 0.1,
                    seed: int = 0, aliases: Mapping[str, Seq[str]] | None = None) -> tuple[list[str], list[str], dict]:
    """Split sequence ids (``"<subject>/<folder>"``) into train and test, never a frame apart.

    Args:
        names: sequence ids.
        test_sequences: glob patterns; a sequence goes to test when one matches its id, or one of
            its ``aliases`` (default: the folder name and the motion name after the outfit).
        test_subjects: subjects whose every sequence goes to test.
        test_fraction, seed: used when neither list is given: the ``round(fraction × n)`` ids
            (at least 1 when fraction > 0 and n ≥ 2) of lowest SHA-256(``"<seed>:<id>"``).
    Returns:
        ``(train ids, test ids, split description for meta.json)``, ids in input order.
    """
    names = list(names)
    if aliases is None:
        aliases = {}
        for n in names:
            folder = n.split("/", 1)[-1]
            aliases[n] = [folder, folder.partition("_")[2]]
    pats = csv_list(test_sequences) or []
    subs = csv_list(test_subjects) or []
    if pats or subs:
        subjects = sorted({n.split("/", 1)[0] for n in names})
        bad = [s for s in subs if s not in subjects]
        if bad:
            raise fail(f"test subject {', '.join(bad)} not among the converted subjects ({', '.join(subjects)})")
        test = set()
        for p in pats:
            hit = [n for n in names if fnmatch.fnmatchcase(n, p) or any(fnmatch.fnmatchcase(a, p) for a in aliases.get(n, ()))]
            if not hit:
                raise fail(f"test sequence {p!r} matches no sequence (ids look like {names[0]!r}; a folder or motion name or a glob also works)")
            test.update(hit)
        test.update(n for n in names if n.split("/", 1)[0] in subs)
        desc = {"method": "given", "test_sequences": pats, "test_subjects": subs}
    else:
        if not 0.0 <= float(test_fraction) < 1.0:
            raise fail(f"test fraction {test_fraction} is not in [0, 1)")
        n = len(names)
        k = int(round(float(test_fraction) * n))
        if test_fraction > 0 and n >= 2:
            k = min(max(k, 1), n - 1)
        else:
            k = 0
        ranked = sorted(names, key=lambda s: hashlib.sha256(f"{seed}:{s}".encode()).hexdigest())
        test = set(ranked[:k])
        desc = {"method": "seeded", "seed": int(seed), "test_fraction": float(test_fraction)}
    train = [n for n in names if n not in test]
    if not train:
        raise fail("the split leaves no training sequence (every sequence matched the test selection)")
    return train, [n for n in names if n in test], desc


SPLITS = ("official", "random", "given")


@dataclass
class RawPlan:
    """What a raw conversion takes: the sequences of each phase and what it leaves out."""

    train: list[RawSequence]
    test: list[RawSequence]
    skipped: list[dict]  # {"sequence", "reason"[, "outfit"]}
    split: dict  # the split's description for meta.json
    gender: str  # male, female or all
    genders: dict[str, str | None]  # gender of every subject found
    genders_source: str
    outfits_skipped: dict[str, int]  # {outfit prefix: folders} of the gender's subjects left out for their outfit

    @property
    def subjects(self) -> list[str]:
        return sorted({s.subject for s in self.train + self.test})


def _split_mode(split, test_sequences, test_subjects) -> str:
    given = bool(csv_list(test_sequences) or csv_list(test_subjects))
    if split is None:
        return "given" if given else "official"
    split = str(split).lower()
    if split not in SPLITS:
        raise fail(f"unknown split {split!r} (official, random; test lists choose the test set themselves)")
    if given and split != "given":
        raise fail(f"--test-sequences/--test-subjects choose the test set themselves: leave out --split {split}")
    if split == "given" and not given:
        raise fail("split given: name the test set with --test-sequences or --test-subjects")
    return split




def _subject_genders(data: str, found: list[str], mode: str) -> tuple[dict[str, str | None], str]:
    """``({subject: gender or None}, where the genders were read)``: ``misc/subj_genders.pkl``,
    else the official subject lists. With the official split, a pickle that contradicts them is refused."""
    gpath = os.path.join(data, MISC_GENDERS)
    pkl = load_subject_genders(gpath) if os.path.isfile(gpath) else None
    genders = {s: (pkl.get(s) if pkl is not None and s in pkl else official_gender(s)) for s in found}
    source = (f"{MISC_GENDERS}" + ("" if all(s in pkl for s in found) else ", else the official subject lists")
              if pkl is not None else "the official subject lists (no misc/subj_genders.pkl)")
    if mode == "official" and pkl is not None:
        for s in found:
            if official_gender(s) and s in pkl and pkl[s] != official_gender(s):
                raise fail(f"{gpath}: subject {s} is {pkl[s]}, but the official {official_gender(s)} protocol lists it; "
                           f"is this the release's gender list?")
    return genders, source


def _of_gender(seqs: list[RawSequence], gender: str, genders, source: str, data: str, skipped: list[dict]):
    """The sequences of the subjects of ``gender``; the others are added to ``skipped``."""
    keep = [s for s in seqs if genders[s.subject] == gender]
    for s in seqs:
        g = genders[s.subject]
        if g != gender:
            skipped.append({"sequence": s.name, "reason": f"subject {s.subject} is {g}" if g else
                            f"gender of subject {s.subject} unknown (not in {MISC_GENDERS})"})
    if not keep:
        found = sorted({s.subject for s in seqs})
        raise fail(f"{data}: no {gender} subject among {', '.join(found)} (genders from {source}); "
                   f"--gender female, male or all chooses")
    return keep


def _official_phases(seqs: list[RawSequence], gender: str, data: str, skipped: list[dict]):
    """``(train, test, split description)`` by :func:`official_phase`; the folders it does not use
    are added to ``skipped``."""
    phase = {}
    for s in seqs:
        ph, why = official_phase(s.subject, s.motion)
        if ph is None:
            skipped.append({"sequence": s.name, "reason": why})
        else:
            phase[s.name] = ph
    train = [s for s in seqs if phase.get(s.name) == "train"]
    test = [s for s in seqs if phase.get(s.name) == "test"]
    if not train:
        raise fail(f"{data}: the official {gender} protocol ({OFFICIAL_SOURCE}) selects no training sequence here "
                   f"(subjects {', '.join(sorted({s.subject for s in seqs}))}); --split random converts any release")
    desc = {"method": "official", "gender": gender, "source": OFFICIAL_SOURCE,
            "excluded_motions": sorted(OFFICIAL_EXCLUDED_MOTIONS),
            "subjects": {g: list(OFFICIAL_SUBJECTS[g]) for g in (GENDERS if gender == "all" else (gender,))}}
    return train, test, desc


def _chosen_phases(seqs: list[RawSequence], mode: str, gender: str, test_sequences, test_subjects,
                   test_fraction: float, seed: int):
    """``(train, test, split description)`` of the seeded split or the given test lists."""
    tr, te, desc = split_sequences([s.name for s in seqs], test_sequences, test_subjects,
                                   test_fraction if mode == "random" else 0.0, seed,
                                   {s.name: [s.folder, s.motion] for s in seqs})
    by = {s.name: s for s in seqs}
    return [by[n] for n in tr], [by[n] for n in te], dict(desc, gender=gender)


def _log_plan(plan: RawPlan, log: Callable[[str], None]) -> None:
    if plan.outfits_skipped:
        log(outfit_summary(plan.outfits_skipped))
    left = len(plan.skipped) - sum(plan.outfits_skipped.values())
    log(f"{plan.split['method']} split, gender {plan.gender}: {len(plan.train)} train and {len(plan.test)} test "
        f"sequences of {len(plan.subjects)} subjects" + (f"; {left} other folders left out (meta.json 'skipped')" if left else ""))
    if not plan.test:
        log("the split has no test sequence")


def plan_raw(data: str, *, subjects=None, gender=None, split=None, test_sequences=None, test_subjects=None,
             test_fraction: float = 0.1, seed: int = 0, outfit_map=None, drop: int = DROP_FRAMES,
             log: Callable[[str], None] | None = None) -> RawPlan:
    """Scan a raw release and choose the sequences of each phase.

    Args:
        split: ``"official"`` (the default without test lists): :func:`official_phase` for every
            folder; ``"random"``: the seeded split by sequence of :func:`split_sequences`; with
            ``test_sequences``/``test_subjects`` the split is ``"given"`` by them.
        gender: ``"male"``, ``"female"`` or ``"all"``; default ``"male"`` for the official split
            (the official packing script's default; each gender is a dataset of its own there) and
            ``"all"`` otherwise. A subject's gender is read from ``misc/subj_genders.pkl`` (see
            :func:`load_subject_genders`), else from the official subject lists; subjects of
            unknown gender are left out of a male or female conversion.
        subjects, outfit_map, drop: see :func:`scan_raw`; test_fraction, seed: see :func:`split_sequences`.
    """
    data = os.fspath(data)
    seqs, skipped = scan_raw(data, subjects, outfit_map, drop)
    mode = _split_mode(split, test_sequences, test_subjects)
    gender = (("male" if mode == "official" else "all") if gender in (None, "") else str(gender).lower())
    if gender not in GENDERS + ("all",):
        raise fail(f"unknown gender {gender!r} (male, female or all)")
    genders, source = _subject_genders(data, sorted({s.subject for s in seqs}), mode)
    if gender != "all":
        seqs = _of_gender(seqs, gender, genders, source, data, skipped)
    if mode == "official":
        train, test, desc = _official_phases(seqs, gender, data, skipped)
    else:
        train, test, desc = _chosen_phases(seqs, mode, gender, test_sequences, test_subjects, test_fraction, seed)
    scope = [e for e in skipped if gender == "all" or genders.get(e["sequence"].split("/", 1)[0]) == gender]
    plan = RawPlan(train, test, skipped, desc, gender, genders, source, skipped_outfits(scope))
    if log:
        _log_plan(plan, log)
    return plan
