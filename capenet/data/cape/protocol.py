"""The official CAPE train/test protocol, written here as data, and the release's gender list.

What follows the official code (qianlim/CAPE ``data/dataset_configs.py``, ``lib/prep_data.py``;
qianlim/cape_utils ``dataset_utils.py``) is a fact about its behaviour re-stated here; none of its
code is used.
"""
from __future__ import annotations

import os
import pickle

from .common import fail

__all__ = ["OFFICIAL_SOURCE", "OFFICIAL_SUBJECTS", "OFFICIAL_EXCLUDED_MOTIONS", "GENDERS", "official_gender",
           "official_phase", "load_subject_genders"]

# The official train/test protocol of the CAPE release, written here as data (facts, not code):
# qianlim/CAPE, data/dataset_configs.py, the dictionaries dataset_male_4clotypes and
# dataset_female_4clotypes that lib/prep_data.py packs (README: "31036 training and 5128 test
# examples" male, "21090 training and 5441 test" female). prep_data.py takes, per subject of the
# gender's list, the folders sequences/<subject>/<outfit>_<motion> whose outfit is one of the four
# types and whose motion is, by exact name, on the phase's motion list and not excluded; other
# folders are not packed. The split is therefore by motion: the same motions are test for every
# subject, and train and test never share a motion (the trial rule below aside).
OFFICIAL_SOURCE = "qianlim/CAPE data/dataset_configs.py (dataset_male_4clotypes, dataset_female_4clotypes)"

#: the subjects of each gender's protocol (train and test alike). The release has more subjects
#: (e.g. 00096, 00145, 03375, 03383); the official configs leave them out.
OFFICIAL_SUBJECTS = {
    "male": ("03284", "00215", "00127", "00122", "00032", "02474", "03394"),
    "female": ("00159", "00134", "03223", "03331"),
}

#: "group 1": the motions most subjects were captured with (all but 00134 and 03375)
OFFICIAL_GROUP1_MOTIONS = frozenset({
    "ballerina_spin", "ATUsquat", "basketball", "bend_back_and_front", "bend_twist", "chicken_wings",
    "flying_eagle", "hips", "improvise", "jumping_jacks", "move_arms", "move_shoulders", "pose_model", "punching",
    "ROM_lower", "ROM_upper", "rotate_hips", "running_on_the_spot", "shoulders_mill", "simple", "soccer",
    "squats", "twist_tilt", "tilt_twist_left", "twist_tilt_left", "walk_march",
})
#: group-1 motions reserved for test ("completely unseen in training"); the others train
OFFICIAL_GROUP1_TEST = frozenset({"ballerina_spin", "soccer", "pose_model", "bend_twist"})

#: "group 2" (00134, 03375): two trials per motion, folders "<outfit>_<motion>_trial<k>"; used by
#: the female protocol only. Trained on: trial 1 of these (trial 2 unused) ...
OFFICIAL_GROUP2_TRAIN = frozenset({"athletics", "ATUsquat", "badminton", "basketball", "ballet1", "box",
                                   "frisbee", "golf", "row", "swim", "twist_tilt", "volleyball"})
#: ... "seen" test motions: trial 1 trained on, trial 2 test ...
OFFICIAL_GROUP2_SEEN = frozenset({"climb", "ski"})
#: ... "unseen" test motions: trial 2 test, trial 1 not used at all.
OFFICIAL_GROUP2_UNSEEN = frozenset({"twist", "soccer"})

#: motions never packed ("excluded due to too much dynamics"), for both genders
OFFICIAL_EXCLUDED_MOTIONS = frozenset({"running_on_the_spot", "jumping_jacks"})

GENDERS = ("male", "female")


def _official_motions(gender: str) -> dict[str, frozenset]:
    g1_train = OFFICIAL_GROUP1_MOTIONS - OFFICIAL_GROUP1_TEST
    if gender == "male":  # the male protocol lists group 1 only
        return {"train": g1_train, "test": OFFICIAL_GROUP1_TEST}
    return {"train": g1_train | {f"{m}_trial1" for m in OFFICIAL_GROUP2_TRAIN | OFFICIAL_GROUP2_SEEN},
            "test": OFFICIAL_GROUP1_TEST | {f"{m}_trial2" for m in OFFICIAL_GROUP2_SEEN | OFFICIAL_GROUP2_UNSEEN}}


def official_gender(subject: str) -> str | None:
    """The protocol (``"male"``/``"female"``) whose subject list has ``subject``, else None."""
    return next((g for g, subs in OFFICIAL_SUBJECTS.items() if subject in subs), None)


def official_phase(subject: str, motion: str) -> tuple[str | None, str]:
    """``("train" | "test" | None, reason)`` of the folder ``<outfit>_<motion>`` of ``subject``
    under the official protocol (exact motion names, as the official packing matches them)."""
    gender = official_gender(subject)
    if gender is None:
        return None, f"subject {subject} is in neither official subject list"
    if motion in OFFICIAL_EXCLUDED_MOTIONS:
        return None, f"motion {motion} is excluded by the official protocol (too much dynamics)"
    lists = _official_motions(gender)
    for phase in ("train", "test"):
        if motion in lists[phase]:
            return phase, f"official {gender} {phase} motion"
    base, _, trial = motion.rpartition("_trial")
    if base and trial == "1" and base in OFFICIAL_GROUP2_UNSEEN:
        return None, f"motion {motion}: trial 1 of an unseen test motion is not used by the official protocol"
    return None, f"motion {motion} is on neither official {gender} motion list"


class _PlainUnpickler(pickle.Unpickler):
    """Admits plain containers and strings only (no classes, no callables but ``_codecs.encode``,
    which protocol-2 pickles use to rebuild bytes)."""

    _OK = {(m, n) for m in ("builtins", "__builtin__") for n in ("dict", "list", "tuple", "set", "frozenset", "str",
                                                                   "bytes", "unicode")} | {("_codecs", "encode")}

    def find_class(self, module, name):
        if (module, name) in self._OK:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"{module}.{name}")


def load_subject_genders(path: str) -> dict[str, str]:
    """``{subject: "male" | "female"}`` from the release's ``misc/subj_genders.pkl`` (a pickled
    dict subject → gender, as the official utilities read it), unpickled with
    :class:`_PlainUnpickler`; it may name subjects the release does not ship."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            obj = _PlainUnpickler(fh, encoding="latin1").load()
    except pickle.UnpicklingError as exc:
        raise fail(f"{path}: the pickle refers to {exc}; a gender list holds only strings, not loading it") from exc
    except Exception as exc:
        raise fail(f"{path}: unreadable pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(obj, dict):
        raise fail(f"{path}: holds a {type(obj).__name__}, expected a dict subject -> gender")
    text = lambda v: v.decode("latin1") if isinstance(v, bytes) else v  # noqa: E731
    out = {}
    for k, v in obj.items():
        k, v = text(k), text(v)
        if not isinstance(k, str) or not isinstance(v, str) or v.strip().lower() not in GENDERS:
            raise fail(f"{path}: entry {k!r}: {v!r} is not a subject's gender (male or female)")
        out[k.strip()] = v.strip().lower()
    return out
