"""The local engine: this machine, as ``verify --jobs`` and ``detect`` have always run."""

from __future__ import annotations

from flowverify.verify.batch import verify_detections


class LocalEngine:
    """``verify``: a fork pool of ``jobs`` processes (one torch thread each), or this process
    when ``jobs`` is 1; ``detect``: this process."""

    name = "local"

    def __init__(self, jobs: int | None = 1, progress: bool = True):
        self.jobs, self.progress = jobs, progress

    def verify(self, spec, dets, paths: dict, verifier=None, output=None):
        """Verdicts aligned with ``dets`` and the skipped images (see ``verify_detections``)."""
        import os

        verifier = spec.build() if verifier is None else verifier
        jobs = self.jobs or os.cpu_count() or 1
        return verify_detections(verifier, dets, paths, jobs=jobs, progress=self.progress)

    def detect(self, spec, images: list[dict], root, detector=None, output=None):
        """Records, skipped images and seconds per image (see ``detect_images``)."""
        # lazy: the detector (torch) loads only for detection jobs
        from flowverify.detect.batch import detect_images

        detector = spec.build() if detector is None else detector
        return detect_images(detector, images, root, progress=self.progress)

    def finish(self) -> None:
        """Nothing to clean: the local engine keeps no work folder."""
