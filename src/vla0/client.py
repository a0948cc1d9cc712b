"""``from vla0.client import PolicyClient``: the client's public names, kept where users' scripts
import them from. The client lives in ``vla0.serve.client``; this module imports no torch.
"""

from vla0.serve.client import (  # noqa: F401
    ClientClosed,
    ClientError,
    EpisodeLost,
    PolicyClient,
    RequestTooLarge,
    ServerError,
    ServerTimeout,
    ServerUnavailable,
)
