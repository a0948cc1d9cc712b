"""The VLM: loading, the families vla0 knows, devices and precision, the decode loop."""


def __getattr__(name: str):  # the names of vla0 0.1's vla0.model module (vla0.moved)
    from vla0.moved import package_attribute

    return package_attribute(__name__, name)
