"""What learns or generates: synthetic data, augmentation, detector and cascade learning, evaluation."""
