"""The student: Audio2Feat/Feat2BS model, data, augmentation, training, evaluation."""
