"""tgvo's science: geometry, sequences, data readers, synthetic world, networks, estimators, evaluation."""
