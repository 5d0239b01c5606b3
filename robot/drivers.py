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


def _check_realman(uri: str) -> None:
    from .realman import RealmanAddress
    RealmanAddress.parse(uri)


# How each driver checks a URI without contacting anything (for a dry run to refuse a bad one too).
CHECKS: dict[str, Callable[[str], None]] = {"realman": _check_realman}


def check_uri(uri: str) -> str:
    """The URI's scheme, once its driver has found the address well-formed; ArmError otherwise."""
    scheme = uri.strip().split("://", 1)[0] if "://" in uri else ""
    if scheme not in DRIVERS:
        raise ArmError(f"robot URI {uri!r}: unknown arm type {scheme!r}; supported: "
                       + ", ".join(f"{s}://HOST:PORT" for s in DRIVERS))
    if scheme in CHECKS:
        CHECKS[scheme](uri)
    return scheme


def connect_arm(uri: str, **kw) -> Arm:
    return DRIVERS[check_uri(uri)](uri, **kw)
