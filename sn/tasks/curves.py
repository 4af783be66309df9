"""The names under which every task logs its curves. TensorBoard sorts its sections by name, so
the ones a user opens it for share the first section, `loss`: the training loss, what validation
reports (Task.validation_values: the test metric, or a loss where validation cannot compute it),
and the test metric (results.json's `metric`) on the test set."""

TRAINING_LOSS = "loss/train"
VALIDATION_MEAN = "loss/validation"
# The median per sample, which one sample that blows up cannot carry as it can the mean
# (docs/results/temporal-diagnosis.md): what plateau schedules and sn.report's "Still improving?" read.
VALIDATION_MEDIAN = "loss/validation_median"
# The test mean, also the metric of TensorBoard's HPARAMS tab.
TEST_MEAN = "loss/test"
