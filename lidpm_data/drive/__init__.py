"""The geometry of a drive: which laser recorded each point (``rings``), a scan's range image (``rangeimage``),
sweep distortion (``deskew``), moving things by visibility (``visibility``), lidar odometry (``odometry``), the
sequence scene (``scene``) and the fused scan + completion (``fusion``)."""
