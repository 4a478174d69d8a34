"""The synthetic SemanticKITTI world: a procedural labelled street mesh scanned by a simulated lidar.

    from lidpm_data.synth import SynthConfig, generate_world, load_truth
    root = generate_world("out", SynthConfig(sequences=["00"], n_scans=20, n_azimuth=512))
    truth = load_truth(root / "sequences" / "00")

The world frame is the lidar frame of the first scan; the road is at ``z = -mount_height`` there.
"""

from .config import SynthConfig
from .world import MovingBox, SynthTruth, generate_world, load_truth

__all__ = ["MovingBox", "SynthConfig", "SynthTruth", "generate_world", "load_truth"]
