"""A plant and a controller in closed loop: the run, its result record, metrics and reports."""
