"""gaittools: build, personalize and evaluate gait-phase estimators from a single thigh IMU."""

__version__ = "0.1.0"
