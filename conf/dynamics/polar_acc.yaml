name: polar_acc
