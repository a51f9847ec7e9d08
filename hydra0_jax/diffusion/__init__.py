"""Flow matching (paper Eq. flow_matching_objective; DESIGN §1.5): the schedule and the samplers (issue 4 item 6)."""
