from jaxskel.cli import entry

entry()
