# Parameters of viz_node (defaults; override with --ros-args -p name:=value).
# Generated from PARAMS in t2s_tools/viz_node.py by scripts/update_node_configs.py.
viz_node:
  ros__parameters:
    # plant whose vehicle is drawn: planar, quad3d
    plant: 'planar'
    # drawing scale of the body and rotors (1 = true size)
    vehicle_scale: 3.0
    # length of a thrust arrow per newton of thrust (m/N)
    arrow_m_per_n: 0.5
    # length of the wind arrow per m/s^2 of disturbance acceleration (m)
    wind_m_per_mps2: 0.3
    # niceness the process runs at (0..19, raised to it at start; the stack's nodes get the CPU first where they compete for a core)
    nice: 10
    # take inputs only once each marker topic has this many subscribers (the recorder: start-up handshake)
    wait_output_subscribers: 0
