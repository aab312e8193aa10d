"""The error shared by the trainers (the DELIP model's SVI and the DRQN baseline)."""


class TrainingError(ValueError):
    """A training run that cannot start or continue; the message says why."""
