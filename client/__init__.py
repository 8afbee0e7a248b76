"""aerorom_client: drive aerorom ROMs served over Zenoh, one time step at a time.

Light on purpose: imports only zenoh, msgpack and numpy.

    from aerorom_client import connect
    with connect("tcp/127.0.0.1:7447") as service:
        roms = service.catalog()
        with service.open(roms[0]["id"]) as session:
            r = session.step(t=0.0, q=[1.0, 0.0, 0.0], mach=8.0)
            r.outputs["cd"], r.fc["cd"], r.seq
"""

from . import errors, options, protocol
from .client import RunReply, Service, Session, StepReply, connect
from .errors import (
    AeroromError,
    InputRejected,
    NoServiceError,
    OutOfBoxRejected,
    SequenceError,
    ServiceError,
    SessionLost,
    StepTimeout,
)
from .protocol import PROTOCOL_VERSION

__version__ = "0.1.0"

__all__ = [
    "connect",
    "Service",
    "Session",
    "StepReply",
    "RunReply",
    "AeroromError",
    "ServiceError",
    "SequenceError",
    "InputRejected",
    "OutOfBoxRejected",
    "StepTimeout",
    "NoServiceError",
    "SessionLost",
    "PROTOCOL_VERSION",
    "errors",
    "options",
    "protocol",
]
