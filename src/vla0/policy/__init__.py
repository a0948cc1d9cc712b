"""A trained checkpoint as a robot policy: ``Policy`` (``reset``, ``predict_chunk``, ``act``), the
one episode stream (``stream``), ensembling (``ensemble``) and observations (``observations``).

    from vla0.policy import Policy

``Policy`` is imported on first use: ``vla0.policy.observations`` is part of the torch-free client.
"""

__all__ = ["Policy"]


def __getattr__(name: str):  # Policy, and the other names of vla0 0.1's vla0.policy module (vla0.moved)
    from vla0.moved import package_attribute

    return package_attribute(__name__, name)
