//! A small, safe subset of Python's pickle protocol (0-2, plus the framing-free opcodes of 3-4),
//! enough to read the numpy object arrays that VPR-Bench stores in `ground_truth_new.npy` and the
//! tensor records of PyTorch weight files (which name their storages by persistent id).
//!
//! Nothing is ever executed: `GLOBAL` only records a name and `REDUCE`/`BUILD` only record their
//! arguments, so an untrusted file can at worst fail to parse. The interpretation of the resulting
//! tree (e.g. "this is numpy's `_reconstruct`") is left to the caller.

/// A decoded pickle value. Lists and objects live in an arena so that memoised references
/// (`BINGET`) see later mutation (`APPENDS`, `BUILD`), as in Python.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    /// Index into [`Pickle::nodes`].
    Ref(usize),
    /// A `module name` pair from `GLOBAL`.
    Global(String, String),
    /// An integer too wide for i64 (LONG1 of more than 8 bytes, such as PyTorch's magic number),
    /// as its little-endian two's-complement bytes.
    BigInt(Vec<u8>),
    /// A persistent id (`BINPERSID`): a reference to data outside the pickle, such as a PyTorch
    /// storage; resolving it is the caller's business.
    Persistent(Box<Value>),
}

/// Mutable containers referenced by [`Value::Ref`].
#[derive(Debug, Clone, PartialEq)]
pub enum Node {
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    /// `callable(*args)` from `REDUCE`, with the state later given by `BUILD`.
    Object {
        callable: Value,
        args: Value,
        state: Option<Value>,
    },
}

/// The result of unpickling: the top value and the arena its references point into.
#[derive(Debug, Clone)]
pub struct Pickle {
    pub root: Value,
    pub nodes: Vec<Node>,
}

impl Pickle {
    /// Follow a reference to its list items (a tuple is accepted too).
    pub fn list<'a>(&'a self, v: &'a Value) -> Option<&'a [Value]> {
        match v {
            Value::Ref(i) => match &self.nodes[*i] {
                Node::List(l) => Some(l),
                _ => None,
            },
            Value::Tuple(t) => Some(t),
            _ => None,
        }
    }

    /// Follow a reference to its dict entries.
    pub fn dict<'a>(&'a self, v: &'a Value) -> Option<&'a [(Value, Value)]> {
        match v {
            Value::Ref(i) => match &self.nodes[*i] {
                Node::Dict(d) => Some(d),
                _ => None,
            },
            _ => None,
        }
    }

    /// Follow a reference to an object node.
    pub fn object(&self, v: &Value) -> Option<(&Value, &Value, Option<&Value>)> {
        match v {
            Value::Ref(i) => match &self.nodes[*i] {
                Node::Object { callable, args, state } => Some((callable, args, state.as_ref())),
                _ => None,
            },
            _ => None,
        }
    }
}

/// Parse pickle bytes; errors say which opcode at which byte offset failed.
pub fn parse(data: &[u8]) -> Result<Pickle, String> {
    parse_prefix(data).map(|(p, _)| p)
}

/// Parse the pickle at the start of `data`, returning it and the number of bytes it took (files such
/// as PyTorch's legacy format hold several pickles back to back, then raw data).
pub fn parse_prefix(data: &[u8]) -> Result<(Pickle, usize), String> {
    let mut m = Machine { data, pos: 0, stack: Vec::new(), marks: Vec::new(), memo: Vec::new(), nodes: Vec::new() };
    let p = m.run()?;
    Ok((p, m.pos))
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: Vec<Option<Value>>,
    nodes: Vec<Node>,
}

impl Machine<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        if self.pos + n > self.data.len() {
            return Err(format!("pickle truncated at byte {}", self.pos));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, String> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().unwrap()))
    }
    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn line(&mut self) -> Result<String, String> {
        let start = self.pos;
        let end = self.data[start..].iter().position(|&b| b == b'\n').ok_or("unterminated pickle text line")?;
        self.pos = start + end + 1;
        String::from_utf8(self.data[start..start + end].to_vec()).map_err(|_| "non-UTF-8 pickle text".to_string())
    }
    fn pop(&mut self) -> Result<Value, String> {
        self.stack.pop().ok_or_else(|| format!("pickle stack underflow at byte {}", self.pos))
    }
    fn pop_mark(&mut self) -> Result<Vec<Value>, String> {
        let m = self.marks.pop().ok_or_else(|| format!("pickle MARK missing at byte {}", self.pos))?;
        if m > self.stack.len() {
            return Err("pickle MARK above stack".into());
        }
        Ok(self.stack.split_off(m))
    }
    fn node(&mut self, n: Node) -> Value {
        self.nodes.push(n);
        Value::Ref(self.nodes.len() - 1)
    }
    fn put(&mut self, idx: usize) -> Result<(), String> {
        let top = self.stack.last().cloned().ok_or("pickle PUT on empty stack")?;
        if idx >= 1 << 24 {
            return Err(format!("pickle memo index {idx} too large"));
        }
        if self.memo.len() <= idx {
            self.memo.resize(idx + 1, None);
        }
        self.memo[idx] = Some(top);
        Ok(())
    }
    fn get(&mut self, idx: usize) -> Result<(), String> {
        let v = self.memo.get(idx).cloned().flatten().ok_or_else(|| format!("pickle memo {idx} unset"))?;
        self.stack.push(v);
        Ok(())
    }
    fn extend_list(&mut self, target: &Value, items: Vec<Value>) -> Result<(), String> {
        match target {
            Value::Ref(i) => match &mut self.nodes[*i] {
                Node::List(l) => {
                    l.extend(items);
                    Ok(())
                }
                _ => Err("pickle APPEND to a non-list".into()),
            },
            _ => Err("pickle APPEND to a non-list".into()),
        }
    }

    fn run(&mut self) -> Result<Pickle, String> {
        loop {
            let at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    // PROTO
                    let v = self.u8()?;
                    if v > 5 {
                        return Err(format!("unsupported pickle protocol {v}"));
                    }
                }
                0x95 => {
                    // FRAME: a length prefix only.
                    self.take(8)?;
                }
                b'.' => {
                    let root = self.pop()?;
                    return Ok(Pickle { root, nodes: std::mem::take(&mut self.nodes) });
                }
                b'(' => self.marks.push(self.stack.len()),
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool(true)),
                0x89 => self.stack.push(Value::Bool(false)),
                b'J' => {
                    let v = i32::from_le_bytes(self.take(4)?.try_into().unwrap());
                    self.stack.push(Value::Int(v.into()));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.stack.push(Value::Int(v.into()));
                }
                b'M' => {
                    let v = self.u16()?;
                    self.stack.push(Value::Int(v.into()));
                }
                0x8a => {
                    // LONG1: little-endian two's complement of n bytes.
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    if n > 8 {
                        let big = Value::BigInt(b.to_vec());
                        self.stack.push(big);
                        continue;
                    }
                    let mut v: i64 = 0;
                    for (i, &x) in b.iter().enumerate() {
                        v |= (x as i64) << (8 * i);
                    }
                    if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                        v -= 1i64 << (8 * n);
                    }
                    self.stack.push(Value::Int(v));
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.take(8)?.try_into().unwrap());
                    self.stack.push(Value::Float(v));
                }
                b'U' | b'C' => {
                    // SHORT_BINSTRING (py2 str) / SHORT_BINBYTES
                    let n = self.u8()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.stack.push(if op == b'U' {
                        Value::Str(String::from_utf8_lossy(&b).into_owned())
                    } else {
                        Value::Bytes(b)
                    });
                }
                b'T' | b'B' => {
                    // BINSTRING / BINBYTES
                    let n = self.u32()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.stack.push(if op == b'T' {
                        Value::Str(String::from_utf8_lossy(&b).into_owned())
                    } else {
                        Value::Bytes(b)
                    });
                }
                b'X' | 0x8c => {
                    // BINUNICODE / SHORT_BINUNICODE
                    let n = if op == b'X' { self.u32()? as usize } else { self.u8()? as usize };
                    let b = self.take(n)?;
                    let s =
                        std::str::from_utf8(b).map_err(|_| format!("invalid UTF-8 string at byte {at}"))?.to_string();
                    self.stack.push(Value::Str(s));
                }
                b')' => self.stack.push(Value::Tuple(Vec::new())),
                b't' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Tuple(items));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err(format!("pickle stack underflow at byte {at}"));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.stack.push(Value::Tuple(items));
                }
                b']' => {
                    let v = self.node(Node::List(Vec::new()));
                    self.stack.push(v);
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    let v = self.node(Node::List(items));
                    self.stack.push(v);
                }
                b'}' => {
                    let v = self.node(Node::Dict(Vec::new()));
                    self.stack.push(v);
                }
                b'a' => {
                    let item = self.pop()?;
                    let list = self.stack.last().cloned().ok_or("pickle APPEND on empty stack")?;
                    self.extend_list(&list, vec![item])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    let list = self.stack.last().cloned().ok_or("pickle APPENDS on empty stack")?;
                    self.extend_list(&list, items)?;
                }
                b's' | b'u' => {
                    let items = if op == b's' {
                        let v = self.pop()?;
                        let k = self.pop()?;
                        vec![k, v]
                    } else {
                        self.pop_mark()?
                    };
                    let d = self.stack.last().cloned().ok_or("pickle SETITEM on empty stack")?;
                    let Value::Ref(i) = d else { return Err("pickle SETITEM on a non-dict".into()) };
                    let Node::Dict(map) = &mut self.nodes[i] else { return Err("pickle SETITEM on a non-dict".into()) };
                    let mut it = items.into_iter();
                    while let (Some(k), Some(v)) = (it.next(), it.next()) {
                        map.push((k, v));
                    }
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.stack.push(Value::Global(module, name));
                }
                0x93 => {
                    // STACK_GLOBAL
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Value::Str(m), Value::Str(n)) => self.stack.push(Value::Global(m, n)),
                        _ => return Err(format!("pickle STACK_GLOBAL without names at byte {at}")),
                    }
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    // `OrderedDict()` (how PyTorch pickles a state dict) is filled by SETITEMS like a
                    // dict, so it becomes one; every other call is only recorded.
                    let v = match &callable {
                        Value::Global(m, n) if m == "collections" && n == "OrderedDict" => self.node(Node::Dict(Vec::new())),
                        _ => self.node(Node::Object { callable, args, state: None }),
                    };
                    self.stack.push(v);
                }
                b'Q' => {
                    // BINPERSID
                    let pid = self.pop()?;
                    self.stack.push(Value::Persistent(Box::new(pid)));
                }
                0x81 => {
                    // NEWOBJ
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let v = self.node(Node::Object { callable, args, state: None });
                    self.stack.push(v);
                }
                b'b' => {
                    let st = self.pop()?;
                    let obj = self.stack.last().cloned().ok_or("pickle BUILD on empty stack")?;
                    match obj {
                        Value::Ref(i) => match &mut self.nodes[i] {
                            Node::Object { state, .. } => *state = Some(st),
                            // An OrderedDict's BUILD carries attributes such as `_metadata`.
                            Node::Dict(_) => {}
                            _ => return Err(format!("pickle BUILD on a non-object at byte {at}")),
                        },
                        _ => return Err(format!("pickle BUILD on a non-object at byte {at}")),
                    }
                }
                b'q' => {
                    let i = self.u8()? as usize;
                    self.put(i)?;
                }
                b'r' => {
                    let i = self.u32()? as usize;
                    self.put(i)?;
                }
                0x94 => {
                    // MEMOIZE
                    let i = self.memo.len();
                    self.put(i)?;
                }
                b'h' => {
                    let i = self.u8()? as usize;
                    self.get(i)?;
                }
                b'j' => {
                    let i = self.u32()? as usize;
                    self.get(i)?;
                }
                b'0' => {
                    self.pop()?;
                }
                b'2' => {
                    let top = self.stack.last().cloned().ok_or("pickle DUP on empty stack")?;
                    self.stack.push(top);
                }
                other => return Err(format!("unsupported pickle opcode 0x{other:02x} at byte {at}")),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `pickle.dumps([1, [2, 3], (4, 'a')], protocol=2)` from CPython.
    #[test]
    fn parses_a_protocol_2_list() {
        let b = b"\x80\x02]q\x00(K\x01]q\x01(K\x02K\x03eK\x04X\x01\x00\x00\x00aq\x02\x86q\x03e.";
        let p = parse(b).unwrap();
        let top = p.list(&p.root).unwrap();
        assert_eq!(top[0], Value::Int(1));
        assert_eq!(p.list(&top[1]).unwrap(), &[Value::Int(2), Value::Int(3)]);
        assert_eq!(top[2], Value::Tuple(vec![Value::Int(4), Value::Str("a".into())]));
    }

    #[test]
    fn memo_shares_mutation_and_bad_input_errors() {
        // EMPTY_LIST, PUT 0, GET 0, MARK, K 7, APPENDS, POP, STOP: the list on the stack is the
        // memoised one, so the APPENDS through the copy is visible.
        let b = b"]q\x00h\x00(K\x07e0.";
        let p = parse(b).unwrap();
        assert_eq!(p.list(&p.root).unwrap(), &[Value::Int(7)]);
        assert!(parse(b"\x80\x02]q\x00(K").unwrap_err().contains("truncated"));
        assert!(parse(b"\xff").unwrap_err().contains("opcode 0xff"));
        assert!(parse(b"e.").is_err());
        // LONG1 negative value: -2 is 0x8a 0x01 0xfe.
        assert_eq!(parse(b"\x8a\x01\xfe.").unwrap().root, Value::Int(-2));
        // PyTorch's legacy magic number 0x1950a86a20f9469cfc6c is a 10-byte LONG1.
        let magic = b"\x80\x02\x8a\x0al\xfc\x9cF\xf9 j\xa8P\x19.";
        assert_eq!(parse(magic).unwrap().root, Value::BigInt(0x1950a86a20f9469cfc6c_u128.to_le_bytes()[..10].to_vec()));
    }
}
