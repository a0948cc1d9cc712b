"""A trained checkpoint as a robot policy: ``Policy`` (``reset``, ``predict_chunk``, ``act``), the
one episode stream (``stream``), ensembling (``ensemble``) and observations (``observations``).

    from vla0.policy import Policy

``Policy`` is imported on first use: ``vla0.policy.observations`` is part of the torch-free client.
"""

__all__ = ["Policy"]


def __getattr__(name: str):
    if name == "Policy":
        from vla0.policy.local import Policy

        return Policy
    raise AttributeError(f"module 'vla0.policy' has no attribute {name!r}")
