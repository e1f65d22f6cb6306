# Parameters of learner_node (defaults; override with --ros-args -p name:=value).
# Declared with these defaults and descriptions in t2s_learner/learner_node.py (a test keeps them equal).
learner_node:
  ros__parameters:
    # learned method: neural, t2s_no_time, t2s_one_scale, t2s
    method: 't2s'
    # episode seed: network initialisation and batch sampling
    seed: 42
    # rate of states and commands (finite-difference step)
    control_rate_hz: 50.0
    # samples kept (the latest)
    buffer_capacity: 5000
    # torch intra-op threads
    torch_threads: 1
    # added to every published version (a restarted learner starts above the versions already in use)
    version_offset: 0
