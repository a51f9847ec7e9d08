"""Flow matching (paper Eq. flow_matching_objective; architecture.md §1.5): the schedule and the samplers."""
