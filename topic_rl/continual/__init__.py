"""Continual-learning strategies (one interface), the BC trainer, CES."""
