# breaks: a file with comments only (an empty document)
# expect: line 1: <document>
