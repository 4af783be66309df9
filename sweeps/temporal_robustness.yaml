# Every run of a temporal sweep on perturbed and other test data (sn.evaluate), then sn.report's
# robustness table beside the clean test:
#   python -m sn.evaluate --sweep outputs/temporal/multirun/<time> --plan sweeps/temporal_robustness.yaml
#   python -m sn.report outputs/temporal/multirun/<time>
# One override line per evaluation; each lands in <run>/evaluations/<its overrides>/.
evaluations:
  - perturb=remesh                      # new connectivity, the same vertex count
  - perturb=decimate                    # half the vertices
  - perturb=noise                       # 0.2 mean edge lengths along the normals
  - perturb=rotation perturb.kind=vertical   # about gravity: the same physics
  - perturb=rotation                    # SO(3): gravity turns with the patch
  - data.test_sources=[cow,elk,mannequin-devil]   # CGAL meshes that no default split uses
