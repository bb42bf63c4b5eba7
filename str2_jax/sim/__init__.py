"""Closed-loop simulation: scene arrays (`scene`), the ego's LQR + bicycle (`dynamics`), IDM agents
(`idm`), observations, steps and rollouts (`world`), planners (`planners`) and nuPlan's closed-loop
score (`metrics`). The CLI is `python -m str2_jax.simulate`."""
