"""Reports: figures (the only matplotlib import), tables and HTML/Markdown assembly."""
