# SkyPilot: sky launch -c str2 launch/skypilot.yaml
# SkyPilot starts the run on every node with SKYPILOT_* variables, mapped here to the STR2_* ones
# that str2_jax.parallel.initialize() reads.
num_nodes: 4
resources:
  accelerators: H100:8
workdir: .
setup: |
  pip install -e .
run: |
  export STR2_COORDINATOR="$(echo "$SKYPILOT_NODE_IPS" | head -n1):12355"
  export STR2_NUM_PROCESSES="$SKYPILOT_NUM_NODES"
  export STR2_PROCESS_ID="$SKYPILOT_NODE_RANK"
  python -m str2_jax.train --config configs/paper.py:moe-100m --workdir runs/str2
