"""Does the vehicle fly the tracking certificate the companion plans with?  Compared by digest.

The planner keeps the box of half-width ``bound_m`` (the certificate's tracking-error bound) clear
around its reference; the vehicle's tracking controller keeps the error inside the box *it* was
calibrated for.  If the two certificates differ, the planner's margin is not the vehicle's and
the guarantee is void, silently.  A vehicle that flies a certificate (``wary sitl``) tells its
digest (``calibration.artifact.certificate_digest``: SHA-256 over the vehicle limits, bounds,
control period and controllers) in three read-only parameters, ``DIGEST_PARAMS``, 72 bits.  At
connect the daemon reads them (:func:`check_vehicle_certificate`):

- all three equal to ours: the same certificate, fly;
- any different, or only some answered: refuse to fly (:class:`CertificateMismatch`), saying
  both digests;
- none answered (a real PX4 or ArduPilot has no such parameter): nothing to compare, said once;
  the companion's certificate is then an assumption about the vehicle (docs/calibration.md).

:func:`verdict` is the pure part (values in, decision out).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from calibration.artifact import DIGEST_PARAMS, TrackingCertificate, digest_param_values


class CertificateMismatch(RuntimeError):
    """The vehicle flies another tracking certificate than the companion plans with."""


def _hex(values: Mapping[str, float | None]) -> str:
    words = [values.get(n) for n in DIGEST_PARAMS]
    return "".join("??????" if w is None else f"{int(w) & 0xFFFFFF:06x}" for w in words)


def verdict(reported: Mapping[str, float | None], ours: Mapping[str, float]) -> bool | None:
    """True: the same certificate; False: another (or a partial answer); None: not reported."""
    got = [reported.get(n) for n in DIGEST_PARAMS]
    if all(v is None for v in got):
        return None
    return all(v is not None and v == ours[n] for v, n in zip(got, DIGEST_PARAMS, strict=True))


def check_vehicle_certificate(
    read_param: Callable[[str], float | None], cert: TrackingCertificate, source: str
) -> str:
    """Read the vehicle's digest parameters with ``read_param(name)`` and compare them with
    ``cert`` (loaded from ``source``).  Returns what to say; raises CertificateMismatch."""
    ours = digest_param_values(cert)
    reported: dict[str, float | None] = {DIGEST_PARAMS[0]: read_param(DIGEST_PARAMS[0])}
    if reported[DIGEST_PARAMS[0]] is not None:  # a vehicle without them: do not wait 3 times
        reported.update({n: read_param(n) for n in DIGEST_PARAMS[1:]})
    ok = verdict(reported, ours)
    if ok is None:
        return (f"the autopilot reports no tracking certificate ({DIGEST_PARAMS[0]} unanswered): "
                f"not compared; planning with {source} (digest {_hex(ours)})")  # fmt: skip
    if not ok:
        raise CertificateMismatch(
            f"the autopilot flies another tracking certificate (digest {_hex(reported)}) than "
            f"the companion plans with ({source}, digest {_hex(ours)}): its tracking-error box "
            "is not the planner's margin; refusing to fly (give both the same calibration "
            "artifact)"
        )
    return f"the autopilot flies the companion's tracking certificate (digest {_hex(ours)})"
