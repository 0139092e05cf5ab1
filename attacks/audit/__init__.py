"""Audits of a defense's claim (docs/audits.md): `run_family(bank, cfg)`, the step game and the bounds;
`step_family` runs the step audit alone on any state of the target (a diverged bank's initial target)."""
from attacks.audit.run import AuditRunConfig, run_family, step_family

__all__ = ["AuditRunConfig", "run_family", "step_family"]
