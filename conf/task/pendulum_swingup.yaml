name: pendulum_swingup
