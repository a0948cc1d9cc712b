"""Training: the loop, the LeRobot dataset, the run folder and its checkpoints, FSDP."""
