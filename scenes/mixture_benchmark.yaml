# The shipped benchmark as a mixture (runs as it is after the README's recipe has made
# data/benchmark and cache/latents): the four seen families, each a quarter of every epoch, and
# the unseen family forest held out like the paper's TartanDrive.
#
#   navwm-train --mixture scenes/mixture_benchmark.yaml --preset default --vae runs/vae/final \
#               --out runs/mixture --stage 1 --steps 3000 --batch 32
#
# Paths are relative to this file's folder (scenes/).
version: 1
members:
  office:
    root: ../data/benchmark
    cache: ../cache/latents
    datasets: [navwm_office]
    weight: 1.0
  warehouse:
    root: ../data/benchmark
    cache: ../cache/latents
    datasets: [navwm_warehouse]
    weight: 1.0
  park:
    root: ../data/benchmark
    cache: ../cache/latents
    datasets: [navwm_park]
    weight: 1.0
  street:
    root: ../data/benchmark
    cache: ../cache/latents
    datasets: [navwm_street]
    weight: 1.0
  forest:
    root: ../data/benchmark
    cache: ../cache/latents
    datasets: [navwm_forest]
    split: test
    role: unseen
