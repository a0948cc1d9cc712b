"""Training: the loop, the LeRobot dataset, the run folder and its checkpoints, FSDP."""


def __getattr__(name: str):  # the names of vla0 0.1's vla0.train module (vla0.moved)
    from vla0.moved import package_attribute

    return package_attribute(__name__, name)
