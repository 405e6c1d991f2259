"""Analyses of results folders and single episodes, the library side of `scripts/`.

* `pooling`: pieces of one table (evaluate folders) pooled into one, paired differences;
* `goal_leaves`: how maze episodes arrive at the goal and whether they leave it again;
* `intervention`: one pushed locomotion episode: the push and the decisions around it;
  `intervention_files`: what it writes (KL curve, GIF frames, episode.json).

The KL-vs-failure separation is `rdm_jax.failure_prediction`.
"""
