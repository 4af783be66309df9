# Every run of a classification sweep on perturbed test shapes (sn.evaluate), then sn.report's
# robustness table beside the clean test:
#   python -m sn.evaluate --sweep outputs/classification/multirun/<time> --plan sweeps/classification_robustness.yaml
#   python -m sn.report outputs/classification/multirun/<time>
evaluations:
  - perturb=remesh
  - perturb=decimate
  - perturb=noise
  - perturb=rotation
