# The clean dm_control render (no distractor).
source: none
mask: none        # nothing is composited
grayscale: false
