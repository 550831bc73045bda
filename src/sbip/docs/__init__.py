"""Generated documents and figure templates in Markdown."""
