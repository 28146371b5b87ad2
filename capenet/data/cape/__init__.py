"""Reader for the public CAPE dataset: the user's licensed files → the project's packed layout.

The CAPE dataset and SMPL are licensed for non-commercial research and may not be
redistributed: nothing of them is in this repository. A user who holds them converts them with

    python -m capenet.data.cape --data /path/to/cape_release --out data/cape/male \\
        --smpl-model /path/to/SMPL_NEUTRAL.npz [--gender male|female|all] [--split official|random]

and gets a folder in the layout of :mod:`capenet.data.layout` (``<phase>_disp/pose/rot/
clo_label/seq.npy``, ``meta.json``) plus ``body.npz``, a :class:`cape_addon.core.body.Body`
asset of the dataset's topology, so that training needs nothing else. The output folder is the
user's (``data/`` is git-ignored); it holds licensed material and must not be committed or
shared. ``docs/cape-dataset.md`` walks through it.

What follows the official code (qianlim/CAPE ``lib/prep_data.py``, ``data/dataset_configs.py``;
qianlim/cape_utils ``dataset_utils.py``) is a fact about its behaviour re-stated here; none of its
code is used.

The modules, one job each (import the one you use; this package re-exports nothing):

* :mod:`~capenet.data.cape.convert`: ``convert`` (the trainer's entry point), ``convert_raw``,
  ``convert_packed``, ``detect_layout``;
* :mod:`~capenet.data.cape.release`: the raw release: sequence folders, outfits, minimal bodies, frames;
* :mod:`~capenet.data.cape.packed`: the packed training files the official ``lib/prep_data.py`` writes;
* :mod:`~capenet.data.cape.protocol`: the official train/test protocol as data, the release's gender list;
* :mod:`~capenet.data.cape.split`: the split by sequence (official, seeded or given) of a raw release;
* :mod:`~capenet.data.cape.badframes`: corrupt frames, skipped and counted up to a threshold;
* :mod:`~capenet.data.cape.meshes`: the user's mesh and triangle-list files;
* :mod:`~capenet.data.cape.smpl`: the user's SMPL model file and the body asset built from it;
* :mod:`~capenet.data.cape.assets`: the vertices, faces and clothing vertices of ``body.npz``;
* :mod:`~capenet.data.cape.output`: the output folder: fingerprint of the inputs, reuse, staging;
* :mod:`~capenet.data.cape.cli`: the command line (also ``python -m capenet.data.cape``);
* :mod:`~capenet.data.cape.common`: :class:`~capenet.data.cape.common.CapeDataError` (a defect
  of the user's files; the message names the file) and small checked readers.
"""
