"""Evaluation against exact checks: the paper-style protocol, the rig protocol, metrics."""
