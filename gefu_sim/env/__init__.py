"""The driving environment: scenarios, the country road, the reference route, the expert, the gymnasium wrapper."""
