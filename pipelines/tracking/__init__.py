"""MLflow: where runs are tracked, what a run records, runs that end with their process,
and the model registry with its pyfunc models.
"""
