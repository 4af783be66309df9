# Every run of a correspondence sweep on perturbed test shapes (sn.evaluate), then sn.report's
# robustness table beside the clean test:
#   python -m sn.evaluate --sweep outputs/correspondence/multirun/<time> --plan sweeps/correspondence_robustness.yaml
#   python -m sn.report outputs/correspondence/multirun/<time>
# Labels follow by location; geodesic errors use the clean shapes' geodesics (sn.data.shapes.PerturbedShapes).
evaluations:
  - perturb=remesh
  - perturb=decimate
  - perturb=noise
  - perturb=rotation
