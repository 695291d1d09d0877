"""ciql's Python SDK: datasets, training jobs, sweeps and served policies of a ciqld over
gRPC, typed, and a served policy that drops into a robosuite or Gymnasium loop.

    import ciql
    client = ciql.connect("127.0.0.1:50051", token=None)
    policy = client.policy(1)            # a RemotePolicy; policy.spec says what it expects
    action = policy.act(observation)     # numpy (50,) -> (7,), or (B, 50) -> (B, 7)
"""

from . import errors
from .client import Client, connect
from .errors import CiqlError
from .policy import Control, RemotePolicy
from .spec import ActionNumber, Slice, Spec

__all__ = [
    "ActionNumber",
    "CiqlError",
    "Client",
    "Control",
    "RemotePolicy",
    "Slice",
    "Spec",
    "connect",
    "errors",
]
__version__ = "0.1.0"
