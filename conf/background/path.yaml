# A folder of video files (Kinetics) or of frame folders (ILSVRC VID, DAVIS): background.source=/data/kinetics
source: ???
mask: segmentation  # or red_key (CVRL), blue_key (TPC / DreamerPro)
grayscale: false    # true: DBC-style gray background
