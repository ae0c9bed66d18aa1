# The documentation site's Quarto configuration (the one file; nbs/_quarto.yml is a symlink to it).
# `make docs` renders it with nbdev-docs when quarto is installed, otherwise with tools/build_docs.py,
# which reads the site title/description from the generated nbs/nbdev.yml and the sidebar from nbs/sidebar.yml.
# nbs/nbdev.yml and nbs/sidebar.yml are written by nbdev from pyproject.toml and the notebook order:
# they are generated, not committed.
project:
  type: website

format:
  html:
    theme: cosmo
    css: styles.css
    toc: true
    keep-md: true
    html-math-method: katex
  commonmark: default

website:
  navbar:
    background: primary
    search: true
  sidebar:
    style: floating

metadata-files: [nbdev.yml, sidebar.yml]
