"""The built-in federated strategies and personalizations, one a module (registered in :mod:`federated.registry`)."""
