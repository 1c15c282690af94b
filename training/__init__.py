"""Tools that make and judge policies: datasets, demonstration collection, training, closed-loop
evaluation, comparison and the demo. Installed with the `[train]` extra; the model and the service
never import this package."""
