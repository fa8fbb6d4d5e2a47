name: cup_catch  # dm_control ball_in_cup/catch
