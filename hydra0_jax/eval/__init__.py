"""Evaluation (paper §4 "Metrics"; DESIGN §1.9): full-reference metrics and track EPE (`metrics`), the
tracker-based object / gripper EPE of generated video and its tracker floor (`tracking`), and the
qualitative panels of the paper's figures (`panels`)."""
