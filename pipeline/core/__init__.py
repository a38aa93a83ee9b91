"""The spine: stage registry, graph resolution, content-addressed cache and executors."""
