"""Training-data sources: generators and readers that turn public assets into rigged characters."""
