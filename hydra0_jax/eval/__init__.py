"""Evaluation (paper §4 "Metrics"; architecture.md §1.9): full-reference metrics and track EPE (`metrics`), the
perceptual distance LPIPS with AlexNet / VGG16 trunks (`lpips`), the distribution metrics FVD on I3D
features (`fvd`) and FID on Inception-v3 pool features (`fid`), both through the Fréchet distance of
`frechet`, the tracker-based object / gripper EPE of generated video and its tracker floor (`tracking`),
the qualitative panels of the paper's figures (`panels`), paired run comparisons (`compare`), the results
table (`report`), the evaluation entry point `python -m hydra0_jax.eval` (`runner`, with its page `html`
and training curves `plots`) and policy
evaluation in the world model (`policy`, `policies`, `judge`, `policy_stats`), and inverse control with the
world action model (`inverse`, `inverse_scenes`)."""
