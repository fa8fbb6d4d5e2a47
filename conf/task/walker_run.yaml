name: walker_run
