# @package _global_
# CPU-sized, with MPI-FAUST's layout in every family (issue 33): three families (man, homer,
# armadillo), 10 subjects each in 10 poses remeshed to about 1,000 vertices; the last 2 subjects
# of every family are test (80 training shapes a family: 6,320 training pairs; 20 test shapes: 380
# test pairs within and across the test subjects). To fit 2 cores it has fewer families and fewer
# vertices than the paper's FAUST, not fewer shapes per family. Half the paper's width at its
# depth, 2 pairs a batch. Validation: 0.5 % of the training pairs (95), new pairs of training shapes.
# The earlier six-family default of 9 training shapes a family (5 subjects in 3 poses):
#   data.shapes=[man,armadillo,homer,camel,elephant,bear] data.subjects=5 data.poses=3
#   data.test_poses=1 data.val_fraction=0.05
model:
  width: 64
data:
  shapes: [man, homer, armadillo]
  subjects: 10
  test_subjects: 2
  poses: 10
  vertices: 1000
  source_edge_length: 0.015
  val_fraction: 0.005
  batch_size: 2
  num_workers: 0          # on 2 cores a loader process slows the step
trainer:
  max_steps: 1500
  val_check_interval: 375
  log_every_n_steps: 10
