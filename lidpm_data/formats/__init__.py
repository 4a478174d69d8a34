"""File formats: SemanticKITTI trees (``kitti``), point-cloud files (``pointio``, with the PLY / PCD decoders of
``plypcd``) and the SemanticKITTI label table (``labels``)."""
