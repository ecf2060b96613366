"""Developer tools that generate files from the code; not part of the installed package."""
