name: hopper_hop
