"""Running a bundle's networks with onnxruntime (numpy in, numpy out; no bpy, no torch)."""
from __future__ import annotations

import numpy as np

from .body import SMPL_TO_ZUP
from .bundle import Bundle, BundleError
from .errors import InputError


def bundle_to_zup(bundle: Bundle) -> np.ndarray:
    """(3, 3) rotation taking bundle-frame vectors to Blender's frame (Z up, body facing −Y)."""
    up, fwd = bundle.manifest["up_axis"], bundle.manifest["forward_axis"]
    if (up, fwd) == ("Z", "-Y"):
        return np.eye(3)
    if (up, fwd) == ("Y", "+Z"):
        return SMPL_TO_ZUP.copy()
    raise BundleError(f"bundle {bundle.path!r}: unsupported frame up {up} forward {fwd}")


def sample_z(seed: int, latent_size: int) -> np.ndarray:
    """The style code of a seed: z ~ N(0, I), (latent_size,) float32, identical on every platform."""
    rng = np.random.Generator(np.random.PCG64(int(seed) & 0xFFFFFFFFFFFFFFFF))
    return rng.standard_normal(latent_size).astype(np.float32)


def outfit_one_hot(bundle: Bundle, outfit: str | int, batch: int = 1) -> np.ndarray:
    """(batch, n_outfits) float32 one-hot of an outfit name or index."""
    names = bundle.outfits
    i = names.index(outfit) if isinstance(outfit, str) else int(outfit)
    if not 0 <= i < len(names):
        raise InputError(f"outfit {outfit!r} is not one of {names}")
    out = np.zeros((batch, len(names)), np.float32)
    out[:, i] = 1.0
    return out


class Decoder:
    """Batched decoding with a bundle's ``decoder.onnx``.

    Args:
        bundle: a validated :class:`Bundle`.
        threads: onnxruntime intra-op threads (0: onnxruntime's default).
        max_batch: frames per onnxruntime call when decoding a long sequence.
        spinning: whether the threads of batched calls spin between calls (onnxruntime's
            default; False for a worker thread that runs beside Blender's own).

    One frame at a time (live preview) runs in a session whose threads do not spin between
    calls, so that they leave the cores to Blender between frame changes, and on one thread
    unless ``threads`` asks for more (measured on the 2-core bench machine: one frame after an
    idle gap takes 34 ms on 1 thread, 45 ms on 2 threads not spinning, 65 ms spinning:
    docs/performance.md); batches run on ``threads`` threads that spin (onnxruntime's default).
    """

    def __init__(self, bundle: Bundle, threads: int = 0, max_batch: int = 16, spinning: bool = True):
        self.bundle = bundle
        self.threads = threads
        self.max_batch = max_batch
        self.spinning = spinning  # batches' threads spin between calls (False: a worker beside Blender)

    @property
    def session(self):
        """The session of full batches (``max_batch`` frames)."""
        return self.session_for(self.max_batch)

    def session_for(self, batch: int):
        """The onnxruntime session that decodes ``batch`` frames per call."""
        if batch > 1:
            return self.bundle.session("decoder", self.threads, spinning=self.spinning)
        return self.bundle.session("decoder", self.threads or 1, spinning=False)

    def decode(self, z: np.ndarray, pose: np.ndarray, outfit: np.ndarray, progress=None,
               motion: np.ndarray | None = None, dynamics: float = 1.0) -> np.ndarray:
        """Clothing displacements in the bundle frame.

        Args:
            z: (B, nz) or (nz,) latent codes (broadcast over frames).
            pose: (B, 9·n_joints) pose features (:func:`cape_addon.core.conditioning.condition_sequence`).
            outfit: (B, n_outfits) or (n_outfits,) one-hot.
            progress: optional callable(done, total) after each chunk; may raise to cancel.
            motion: (B, motion size) the motion window of each frame, for a bundle with a motion
                input (:func:`condition_sequence`); None: no motion (the dynamic part is off).
            dynamics: the Dynamics amount (0–2): the dynamic part's scale; 0 is exactly the
                pose-only model. Ignored by pose-only bundles.
        Returns:
            (B, V, 3) float32 metres.
        """
        pose = np.ascontiguousarray(pose, dtype=np.float32)
        B = pose.shape[0]
        z = np.broadcast_to(np.asarray(z, np.float32).reshape(-1, self.bundle.latent_size), (B, self.bundle.latent_size))
        outfit = np.broadcast_to(np.asarray(outfit, np.float32).reshape(-1, len(self.bundle.outfits)), (B, len(self.bundle.outfits)))
        feeds = {"z": z, "pose": pose, "outfit": outfit}
        spec = self.bundle.motion
        if spec is not None:
            dynamics = check_dynamics(dynamics)
            if motion is None:
                motion, dynamics = np.zeros((B, spec.size), np.float32), 0.0
            motion = np.asarray(motion, np.float32)
            if motion.shape != (B, spec.size):
                raise InputError(f"motion must be ({B}, {spec.size}), got {motion.shape}")
            feeds["motion"] = motion
            feeds["dynamics"] = np.full((B, 1), dynamics, np.float32)
        for name, arr in feeds.items():
            if not np.isfinite(arr).all():
                raise InputError(f"{name} contains NaN or infinity")
        out = np.empty((B, self.bundle.vertex_count, 3), np.float32)
        session = self.session_for(min(B, self.max_batch))
        for s in range(0, B, self.max_batch):
            e = min(B, s + self.max_batch)
            out[s:e] = session.run(["offsets"], {k: np.ascontiguousarray(v[s:e]) for k, v in feeds.items()})[0]
            if progress is not None:
                progress(e, B)
        if not np.isfinite(out).all():
            raise InputError("the decoder produced NaN or infinite offsets")
        return out


#: the largest Dynamics amount (the dynamic part's scale); 1 is what the model learned
MAX_DYNAMICS = 2.0


def check_dynamics(amount) -> float:
    """``amount`` as a float, or ValueError where it is not a number in [0, MAX_DYNAMICS]."""
    a = float(amount)
    if not (np.isfinite(a) and 0.0 <= a <= MAX_DYNAMICS):
        raise InputError(f"dynamics must be a number from 0 to {MAX_DYNAMICS:g}, got {amount!r}")
    return a


def encode(bundle: Bundle, offsets: np.ndarray, threads: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Encode rest-pose displacements (B, V, 3) metres, bundle frame → (mean, logvar) (B, nz)."""
    offsets = np.ascontiguousarray(offsets, dtype=np.float32)
    if offsets.ndim == 2:
        offsets = offsets[None]
    if offsets.shape[1:] != (bundle.vertex_count, 3):
        raise InputError(f"offsets must be (B, {bundle.vertex_count}, 3), got {offsets.shape}")
    if not np.isfinite(offsets).all():
        raise InputError("offsets contain NaN or infinity")
    mean, logvar = bundle.session("encoder", threads).run(["mean", "logvar"], {"offsets": offsets})
    return mean, logvar
