"""One router per resource: demonstrations, training jobs, models, robots (active models), health."""
