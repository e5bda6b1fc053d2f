# The paper's training mixture (NavWM section 4.1): RECON, SCAND, GoStanford and SACSoN (HuRoN)
# seen, TartanDrive held out as the unseen test. An example with placeholder paths: process the
# datasets with the visualnav-transformer scripts into one GNM root, copy their data_config.yaml
# into it (it gives each dataset's metric_waypoint_spacing: recon 0.25, scand 0.38, go_stanford
# 0.12, sacson 0.255, tartan_drive 0.72 m/frame), then
#
#   navwm-label --data /path/to/gnm --depth-model /path/to/Depth-Anything-V2-Small-hf \
#               --sam-model /path/to/sam-vit-base --datasets recon scand go_stanford sacson
#   navwm-cache-latents --data /path/to/gnm --vae runs/vae/final --out /path/to/cache/gnm
#   navwm-train --mixture scenes/mixture_gnm_example.yaml --semantic-mode features \
#               --vae runs/vae/final --out runs/gnm --stage 1 --steps 3000
#
# Relative paths are relative to this file's folder. `weight` is a member's share of every
# epoch's samples (normalised over the seen members); the paper gives no per-dataset weights, so
# all are 1 here. Unseen members are never sampled for training.
version: 1
members:
  recon:
    root: /path/to/gnm
    cache: /path/to/cache/gnm
    datasets: [recon]
    weight: 1.0
    role: seen
  scand:
    root: /path/to/gnm
    cache: /path/to/cache/gnm
    datasets: [scand]
    weight: 1.0
    role: seen
  go_stanford:
    root: /path/to/gnm
    cache: /path/to/cache/gnm
    datasets: [go_stanford]
    weight: 1.0
    role: seen
  sacson:
    root: /path/to/gnm
    cache: /path/to/cache/gnm
    datasets: [sacson]
    weight: 1.0
    role: seen
  tartan_drive:
    root: /path/to/gnm
    cache: /path/to/cache/gnm
    datasets: [tartan_drive]
    split: test
    role: unseen
