"""Video head-pose tracking: warm-started fits, a learned failure check, identity over frames,
online adaptation of the cascade's last stage (``d3dmm track``)."""
