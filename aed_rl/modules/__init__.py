"""TensorDictModules of the AED world action model."""
