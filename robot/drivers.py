"""Pick the driver for a robot URI: one `Arm` protocol, one module per arm family.

`realman://HOST:PORT` -> `realman.RealmanArm` (official SDK). Another arm family adds a module
implementing `arm.Arm` and one line in `DRIVERS` (a UR driver through `ur-rtde` would register
`ur://HOST`); the capture and motion code never changes.
"""

from __future__ import annotations

from typing import Callable

from .arm import Arm, ArmError


def _realman(uri: str, **kw) -> Arm:
    from .realman import RealmanArm
    return RealmanArm.connect(uri, **kw)


DRIVERS: dict[str, Callable[..., Arm]] = {"realman": _realman}


def connect_arm(uri: str, **kw) -> Arm:
    scheme = uri.split("://", 1)[0] if "://" in uri else ""
    if scheme not in DRIVERS:
        raise ArmError(f"robot URI {uri!r}: unknown arm type {scheme!r}; supported: "
                       + ", ".join(f"{s}://HOST:PORT" for s in DRIVERS))
    return DRIVERS[scheme](uri, **kw)
