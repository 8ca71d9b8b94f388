"""curate: offline data curation for robot-learning video datasets with the World Value Model."""

__version__ = "0.1.0"
