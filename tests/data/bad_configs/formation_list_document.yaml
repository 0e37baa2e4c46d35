# breaks: a list instead of a mapping
# expect: line 3: <document>
- [1, 2]  # <-- broken here
- [2, 3]
