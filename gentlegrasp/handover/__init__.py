"""The handover: marker geometry and plausibility, the executive's state machine."""
