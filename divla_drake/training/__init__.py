"""The trainers, and the schedules, EMA and logging they share."""
